//! Properties of the batched K-means: monotone inertia, the K = 1 and K = L limits, recovery of
//! blob centers, agreement with the faer reference, and bit-identical output across runs,
//! batch compositions and thread counts.

use burn::tensor::{Device, Int, Tensor, TensorData};
use oflow_factorization::reference;
use oflow_factorization::{Clustering, FactorizerConfig, KMeansConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `b` frames of `l` points in `d` dims around `centers` random blob centers (spread 10,
/// noise 0.5). Returns the features and each frame's centers.
fn blobs(b: usize, l: usize, d: usize, centers: usize, seed: u64) -> (Vec<f32>, Vec<Vec<f32>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut data = Vec::with_capacity(b * l * d);
    let mut all_centers = Vec::new();
    for _ in 0..b {
        let c: Vec<f32> = (0..centers * d)
            .map(|_| rng.random_range(-10.0..10.0))
            .collect();
        for i in 0..l {
            let which = i % centers;
            for j in 0..d {
                let noise: f32 = rng.random_range(-0.5..0.5);
                data.push(c[which * d + j] + noise);
            }
        }
        all_centers.push(c);
    }
    (data, all_centers)
}

fn tensor(data: &[f32], shape: [usize; 3]) -> Tensor<3> {
    Tensor::<3>::from_data(TensorData::new(data.to_vec(), shape), &Device::flex())
}

fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

fn ints(t: Tensor<2, Int>) -> Vec<i64> {
    t.into_data().convert::<i64>().try_to_vec::<i64>().unwrap()
}

fn run(data: &[f32], shape: [usize; 3], config: &KMeansConfig) -> Clustering {
    config.init().unwrap().forward(tensor(data, shape)).unwrap()
}

#[test]
fn inertia_never_increases_across_iterations() {
    for (k, seed) in [(2, 1), (4, 2), (8, 3), (8, 4)] {
        // Overlapping blobs (more clusters than blobs) make Lloyd's iterations move a lot.
        let (data, _) = blobs(4, 96, 6, 3, seed);
        let config = KMeansConfig {
            iters: 12,
            ..KMeansConfig::new(k)
        };
        let out = run(&data, [4, 96, 6], &config);
        let inertia = floats(out.inertia.clone());
        for frame in 0..4 {
            let trace: Vec<f32> = out.inertia_trace.iter().map(|t| t[frame]).collect();
            for pair in trace.windows(2) {
                assert!(
                    pair[1] <= pair[0] * (1.0 + 1e-5),
                    "K = {k}: trace {trace:?}"
                );
            }
            assert!(inertia[frame] <= trace.last().unwrap() * (1.0 + 1e-5));
        }
    }
}

#[test]
fn one_cluster_is_the_mean() {
    let (data, _) = blobs(3, 40, 5, 4, 5);
    let out = run(&data, [3, 40, 5], &KMeansConfig::new(1));
    let centroids = floats(out.centroids);
    let inertia = floats(out.inertia);
    for frame in 0..3 {
        let rows = &data[frame * 200..(frame + 1) * 200];
        let mut total = 0.0f64;
        for j in 0..5 {
            let mean = rows
                .iter()
                .skip(j)
                .step_by(5)
                .map(|v| *v as f64)
                .sum::<f64>()
                / 40.0;
            assert!((centroids[frame * 5 + j] as f64 - mean).abs() < 1e-4);
            total += rows
                .iter()
                .skip(j)
                .step_by(5)
                .map(|v| (*v as f64 - mean).powi(2))
                .sum::<f64>();
        }
        assert!((inertia[frame] as f64 - total).abs() < 1e-3 * total);
    }
    assert_eq!(ints(out.assignments), vec![0; 120]);
    assert_eq!(out.sizes, vec![vec![40]; 3]);
}

#[test]
fn as_many_clusters_as_points_leaves_no_inertia() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let data: Vec<f32> = (0..2 * 12 * 3)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let out = run(&data, [2, 12, 3], &KMeansConfig::new(12));
    assert!(floats(out.inertia).iter().all(|i| *i < 1e-6));
    assert_eq!(out.sizes, vec![vec![1; 12]; 2]);
    let mut labels = ints(out.assignments)[..12].to_vec();
    labels.sort();
    assert_eq!(labels, (0..12).collect::<Vec<i64>>());
}

#[test]
fn well_separated_blobs_are_recovered() {
    let (data, centers) = blobs(6, 128, 8, 4, 7);
    let out = run(&data, [6, 128, 8], &KMeansConfig::new(4));
    let got = floats(out.centroids);
    for (frame, truth) in centers.iter().enumerate() {
        for c in got[frame * 32..(frame + 1) * 32].chunks(8) {
            // Each found centroid sits on one true center (noise ±0.5, 32 points per blob).
            let nearest = truth
                .chunks(8)
                .map(|t| t.iter().zip(c).map(|(a, b)| (a - b).powi(2)).sum::<f32>())
                .fold(f32::INFINITY, f32::min);
            assert!(
                nearest < 0.05,
                "frame {frame}: centroid {c:?} is {nearest} from a center"
            );
        }
    }
    assert_eq!(out.sizes, vec![vec![32; 4]; 6]);
}

#[test]
fn tensor_version_matches_the_faer_reference() {
    for (k, tol) in [(1, None), (2, None), (4, None), (8, None), (8, Some(1e-4))] {
        let (data, _) = blobs(5, 64, 6, 5, 10 + k as u64);
        let config = KMeansConfig {
            tolerance: tol,
            ..KMeansConfig::new(k)
        };
        let out = run(&data, [5, 64, 6], &config);
        let reference = reference::kmeans(&data, [5, 64, 6], &config).unwrap();
        let labels = ints(out.assignments);
        let centroids = floats(out.centroids);
        let inertia = floats(out.inertia);
        for (frame, r) in reference.iter().enumerate() {
            let got: Vec<usize> = labels[frame * 64..(frame + 1) * 64]
                .iter()
                .map(|v| *v as usize)
                .collect();
            assert_eq!(got, r.assignments, "K = {k}, frame {frame}");
            assert_eq!(out.sizes[frame], r.sizes);
            assert_eq!(out.iterations[frame], r.iterations);
            for (a, b) in centroids[frame * k * 6..(frame + 1) * k * 6]
                .iter()
                .zip(&r.centroids)
            {
                assert!((*a as f64 - b).abs() < 1e-4, "K = {k}: {a} vs {b}");
            }
            assert!((inertia[frame] as f64 - r.inertia).abs() < 1e-4 * r.inertia.max(1.0));
        }
    }
}

#[test]
fn tolerance_stops_early_without_losing_quality() {
    let (data, _) = blobs(4, 64, 4, 4, 20);
    let fixed = run(&data, [4, 64, 4], &KMeansConfig::new(4));
    let early = run(
        &data,
        [4, 64, 4],
        &KMeansConfig {
            tolerance: Some(1e-4),
            ..KMeansConfig::new(4)
        },
    );
    assert!(
        early.iterations.iter().all(|i| *i < 8),
        "{:?}",
        early.iterations
    );
    assert_eq!(fixed.iterations, vec![8; 4]);
    for (a, b) in floats(early.inertia).iter().zip(floats(fixed.inertia)) {
        assert!((a - b).abs() <= 1e-3 * b.max(1.0));
    }
}

#[test]
fn more_clusters_than_distinct_points_stays_finite() {
    // Two distinct values, four clusters: seeding must duplicate centers, which leaves
    // clusters empty; re-seeding cannot fill them, and the output must still be sane.
    let data: Vec<f32> = (0..10)
        .flat_map(|i| if i < 5 { [0.0, 0.0] } else { [1.0, 1.0] })
        .collect();
    let out = run(&data, [1, 10, 2], &KMeansConfig::new(4));
    assert!(floats(out.centroids).iter().all(|v| v.is_finite()));
    assert_eq!(floats(out.inertia), vec![0.0]);
    assert_eq!(out.sizes[0].iter().sum::<usize>(), 10);
    assert!(out.sizes[0].windows(2).all(|w| w[0] >= w[1]));
}

#[test]
fn output_is_bit_identical_across_runs_batches_and_threads() {
    let (data, _) = blobs(8, 256, 32, 6, 30);
    let shape = [8, 256, 32];
    let config = FactorizerConfig::default();
    let factorize = |data: &[f32], shape: [usize; 3]| {
        let out = config.init().unwrap().forward(tensor(data, shape)).unwrap();
        let labels: Vec<Vec<i64>> = out
            .levels
            .iter()
            .map(|c| ints(c.assignments.clone()))
            .collect();
        (
            floats(out.prototypes)
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<u32>>(),
            labels,
        )
    };
    let once = factorize(&data, shape);
    assert_eq!(once, factorize(&data, shape), "two runs differ");
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let again = pool.install(|| factorize(&data, shape));
        assert_eq!(once, again, "{threads} threads differ");
    }
    // Frame 3 alone equals frame 3 within the batch.
    let alone = factorize(&data[3 * 256 * 32..4 * 256 * 32], [1, 256, 32]);
    assert_eq!(alone.0, once.0[3 * 15 * 32..4 * 15 * 32].to_vec());
    for (level, labels) in alone.1.iter().enumerate() {
        assert_eq!(labels, &once.1[level][3 * 256..4 * 256].to_vec());
    }
}

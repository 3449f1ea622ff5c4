//! `cargo xtask bench <sim|data|encoder|foresight|factorization|policy|all>`: release-build benchmarks. Each is a `harness = false`
//! bench target that prints a Markdown table; copy it into `docs/BENCHMARKS.md` with the
//! machine it ran on.

use anyhow::{Result, bail};

use crate::{cargo, phase, run_cmd};

pub fn run(args: &[String]) -> Result<()> {
    let which = args.first().map(String::as_str).unwrap_or("all");
    let targets: &[(&str, &str)] = match which {
        "sim" => &[("oflow-sim", "sim")],
        "data" => &[("oflow-data", "data")],
        "encoder" => &[("oflow-encoder", "encoder")],
        "foresight" => &[("oflow-foresight", "foresight")],
        "factorization" => &[("oflow-factorization", "factorize")],
        "policy" => &[("oflow-policy", "policy")],
        "all" => &[
            ("oflow-sim", "sim"),
            ("oflow-data", "data"),
            ("oflow-encoder", "encoder"),
            ("oflow-foresight", "foresight"),
            ("oflow-factorization", "factorize"),
            ("oflow-policy", "policy"),
        ],
        other => {
            bail!(
                "unknown benchmark '{other}': expected sim, data, encoder, foresight, factorization, policy or all"
            )
        }
    };
    for (package, bench) in targets {
        phase(&format!("bench {bench}"), || {
            run_cmd(cargo().args(["bench", "-p", package, "--bench", bench]))
        })?;
    }
    Ok(())
}

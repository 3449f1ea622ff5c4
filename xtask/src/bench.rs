//! `cargo xtask bench <sim|data|encoder|foresight|factorization|policy|server|all> [ARGS]`:
//! release-build benchmarks (ARGS go to the bench binary: `bench server POLICY`). Each is a `harness = false`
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
        "server" => &[("oflow-server", "server")],
        "all" => &[
            ("oflow-sim", "sim"),
            ("oflow-data", "data"),
            ("oflow-encoder", "encoder"),
            ("oflow-foresight", "foresight"),
            ("oflow-factorization", "factorize"),
            ("oflow-policy", "policy"),
            ("oflow-server", "server"),
        ],
        other => {
            bail!(
                "unknown benchmark '{other}': expected sim, data, encoder, foresight, factorization, policy, server or all"
            )
        }
    };
    for (package, bench) in targets {
        phase(&format!("bench {bench}"), || {
            let mut cmd = cargo();
            cmd.args(["bench", "-p", package, "--bench", bench]);
            if args.len() > 1 {
                // cargo runs benches in the package folder: paths are the workspace's.
                cmd.arg("--").args(args[1..].iter().map(|a| {
                    let p = crate::root().join(a);
                    if p.exists() {
                        p.into_os_string()
                    } else {
                        a.into()
                    }
                }));
            }
            run_cmd(&mut cmd)
        })?;
    }
    Ok(())
}

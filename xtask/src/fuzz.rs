//! `cargo xtask fuzz [--minutes N]`: the long run of the fuzz harnesses in
//! `tests/tests/fuzz.rs` (safetensors headers and policy metadata, LeRobot metadata and
//! parquet, server requests, TOML configs, the MP4 demuxer and AV1 decoder), every harness for
//! N minutes side by side. Each
//! prints its case count; a failing case is saved under `target/tmp/fuzz-failures/` and names
//! the regression folder to commit it to. `cargo xtask test` runs the short pass.

use anyhow::{Result, bail};

use crate::{cargo, phase, run_cmd};

pub fn run(args: &[String]) -> Result<()> {
    let mut minutes = 10.0f64;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--minutes" => {
                let value = it.next().map(String::as_str).unwrap_or("");
                minutes = match value.parse::<f64>() {
                    Ok(m) if m > 0.0 && m.is_finite() => m,
                    _ => bail!("--minutes '{value}': expected a positive number of minutes"),
                };
            }
            other => {
                bail!("unknown option '{other}' for `cargo xtask fuzz` (expected --minutes N)")
            }
        }
    }
    let seconds = format!("{}", minutes * 60.0);
    phase("fuzz", || {
        run_cmd(cargo().env("OFLOW_FUZZ_SECONDS", &seconds).args([
            "test",
            "-p",
            "oflow-tests",
            "--test",
            "fuzz",
            "--",
            "--nocapture",
            "--test-threads",
            "5",
        ]))
    })?;
    Ok(())
}

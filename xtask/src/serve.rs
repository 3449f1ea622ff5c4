//! `oflow serve` as a child process for the tasks that drive it with a Python client (the
//! openpi-client check of `cargo xtask test`, the MetaWorld evaluation): start it on a free
//! port, read the port it prints, and stop it with SIGTERM, which must end it cleanly.

use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

use crate::{root, run_cmd};

/// A running `oflow serve`.
pub struct Served {
    child: Child,
    /// The port it listens on (127.0.0.1).
    pub port: String,
}

impl Served {
    /// `oflow serve --policy POLICY --port 0 ARGS`, its stderr going to `stderr`.
    pub fn start(oflow: &Path, policy: &Path, args: &[&str], stderr: Stdio) -> Result<Self> {
        let mut child = Command::new(oflow)
            .arg("serve")
            .arg("--policy")
            .arg(policy)
            .args(["--port", "0"])
            .args(args)
            .current_dir(root())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .with_context(|| format!("starting {}", oflow.display()))?;
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().expect("piped stdout")).read_line(&mut line)?;
        match line
            .trim()
            .rsplit(':')
            .next()
            .filter(|p| p.parse::<u16>().is_ok())
        {
            Some(port) => Ok(Self {
                port: port.to_string(),
                child,
            }),
            None => {
                let _ = child.kill();
                bail!(
                    "oflow serve on {} printed {line:?}, expected 'listening on ws://HOST:PORT'",
                    policy.display()
                )
            }
        }
    }

    /// SIGTERM, then require a clean exit within 20 s.
    pub fn stop(mut self) -> Result<()> {
        run_cmd(Command::new("kill").args(["-TERM", &self.child.id().to_string()]))?;
        let deadline = Instant::now() + Duration::from_secs(20);
        let status = loop {
            if let Some(status) = self.child.try_wait()? {
                break status;
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                bail!("oflow serve did not stop within 20 s of SIGTERM");
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        if !status.success() {
            bail!("oflow serve exited with {status} after SIGTERM, expected a clean exit");
        }
        Ok(())
    }
}

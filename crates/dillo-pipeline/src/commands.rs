//! The `dillo` binary as a child process: how the demo's from-scratch path and the reproduction
//! run each stage, so that every stage is a command a user can rerun by hand.
use std::path::PathBuf;

use crate::PipelineError;

/// Runs `dillo` subcommands.
#[derive(Debug, Clone)]
pub struct DilloCommand {
    /// The `dillo` executable.
    pub exe: PathBuf,
}

impl DilloCommand {
    /// The running executable (what the CLI passes).
    pub fn current() -> Result<Self, PipelineError> {
        let exe = std::env::current_exe()
            .map_err(|e| PipelineError::Config(format!("locating the dillo binary: {e}")))?;
        Ok(DilloCommand { exe })
    }

    /// Runs `dillo ARGS` (echoed on standard error) and waits; an unsuccessful exit is an error
    /// naming the command.
    pub fn run(&self, args: &[String]) -> Result<(), PipelineError> {
        eprintln!("+ dillo {}", args.join(" "));
        let status = std::process::Command::new(&self.exe)
            .args(args)
            .status()
            .map_err(|e| PipelineError::io(&self.exe, e))?;
        if !status.success() {
            return Err(PipelineError::Config(format!(
                "`dillo {}` failed ({status})",
                args.join(" ")
            )));
        }
        Ok(())
    }
}

/// Owned arguments.
pub fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// The checked-out commit (empty outside a git work tree).
pub fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

//! The `dillo` binary as a child process: how the demo's from-scratch path and the reproduction
//! run each stage, so that every stage is a command a user can rerun by hand.
use std::path::{Path, PathBuf};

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

impl DilloCommand {
    /// The one resume rule of the staged runs: a stage whose `done` file exists is skipped;
    /// otherwise `dillo ARGS` runs and must leave `done` behind (a stage that exits cleanly
    /// without its output is an error naming both). Returns whether the stage ran.
    pub fn run_stage(&self, done: &Path, args: &[String]) -> Result<bool, PipelineError> {
        if done.is_file() {
            eprintln!("= dillo {} (done: {})", args.join(" "), done.display());
            return Ok(false);
        }
        self.run(args)?;
        if !done.is_file() {
            return Err(PipelineError::artifact(
                done,
                format!("`dillo {}` finished without writing it", args.join(" ")),
            ));
        }
        Ok(true)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// `sh` in place of `dillo`: the stage's arguments become a shell command.
    fn shell() -> DilloCommand {
        DilloCommand {
            exe: PathBuf::from("/bin/sh"),
        }
    }

    #[test]
    fn a_stage_runs_once_and_must_leave_its_output() {
        let tmp = tempfile::tempdir().unwrap();
        let done = tmp.path().join("done");
        let touch = strings(&["-c", &format!("touch {}", done.display())]);
        assert!(shell().run_stage(&done, &touch).unwrap());
        // Done: skipped, even by a command that would fail.
        assert!(!shell()
            .run_stage(&done, &strings(&["-c", "exit 3"]))
            .unwrap());
        // A clean exit without the output is an error naming it.
        let missing = tmp.path().join("missing");
        let e = shell()
            .run_stage(&missing, &strings(&["-c", "true"]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("missing") && e.contains("finished without writing it"),
            "{e}"
        );
        // A failing command is an error naming the command.
        let e = shell()
            .run_stage(&missing, &strings(&["-c", "exit 3"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("exit 3") && e.contains("failed"), "{e}");
    }
}

//! `dillo ... | head`: a closed stdout ends the command quietly (no panic, no backtrace), as it
//! ends any Unix tool.
use std::process::{Command, Stdio};

#[test]
#[cfg(unix)]
fn a_closed_stdout_ends_the_command_without_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    let mut child = Command::new(env!("CARGO_BIN_EXE_dillo"))
        .args([
            "sim",
            "rollout",
            "--task",
            "drawer-open-v3",
            "--episodes",
            "2",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the read end before the command prints anything.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!stderr.contains("Broken pipe"), "{stderr}");
    // Killed by SIGPIPE, like `yes | head -1` ends `yes`.
    assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "{:?}", out.status);
}

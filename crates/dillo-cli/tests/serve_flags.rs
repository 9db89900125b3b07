//! `dillo serve` refuses bad settings before it serves anything, each with a message that names
//! the flag and what it must be.
use std::process::Command;

/// Run `dillo serve` with `args`; it must fail, and its standard error is returned.
fn refused(args: &[&str]) -> String {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let out = Command::new(env!("CARGO_BIN_EXE_dillo"))
        .arg("serve")
        .args(args)
        .current_dir(root)
        .env_remove("DILLO_SERVE_TOKEN")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "{args:?} was accepted: {stderr}");
    stderr
}

#[test]
fn bad_serve_settings_are_refused_naming_the_flag() {
    let e = refused(&["--addr", "0.0.0.0:0"]);
    assert!(
        e.contains("not a loopback address") && e.contains("--token-file"),
        "{e}"
    );
    let e = refused(&["--max-body-kib", "18446744073709551615"]);
    assert!(
        e.contains("--max-body-kib 18446744073709551615") && e.contains("at most"),
        "{e}"
    );
    let e = refused(&["--rate-limit=-3"]);
    assert!(e.contains("rate limit -3"), "{e}");
    let e = refused(&["--max-connections-per-ip", "0"]);
    assert!(e.contains("per-client cap"), "{e}");
    let e = refused(&["--max-ood-score", "nan"]);
    assert!(e.contains("--max-ood-score NaN"), "{e}");
    let e = refused(&["--header-timeout-s", "inf"]);
    assert!(e.contains("--header-timeout-s inf"), "{e}");
}

//! `vla-rl serve` end to end: a tiny checkpoint, the server on a free loopback port, and a
//! Python client (tests/py/serve_client.py, urllib + threads) speaking OpenVLA's deploy
//! protocol: 16 requests one at a time, then the same 16 at once (the same actions, in batches),
//! the double-encoded form, and bad requests answered with a 4xx and the reason. The server
//! decodes over the action tokens (`--actions-only`): a random model's full-vocabulary choice is
//! mostly text tokens, all decoded as the same edge bin, which would hide a mix-up of rows.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

const EXE: &str = env!("CARGO_BIN_EXE_vla-rl");

fn python() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python")
}

/// Kills the server however the test ends.
struct Server(std::process::Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn serve_answers_the_deploy_protocol_batched_and_refuses_bad_requests() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("tiny");
    let out = Command::new(EXE)
        .args(["init-model", "--config", "tiny", "--out", ck.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "init-model: {}", String::from_utf8_lossy(&out.stderr));

    let e = Command::new(EXE).args(["serve", "--checkpoint", dir.path().to_str().unwrap()]).output().unwrap();
    assert!(!e.status.success());
    assert!(String::from_utf8_lossy(&e.stderr).contains("is not an OpenVLA checkpoint folder"));

    let mut child = Command::new(EXE)
        .args(["serve", "--checkpoint", ck.to_str().unwrap(), "--port", "0", "--batch-window-ms", "20"])
        // The action head: a random model's greedy actions then differ between requests.
        .arg("--actions-only")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let _server = Server(child);
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).unwrap();
    // Loopback unless told otherwise.
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://127.0.0.1:"))
        .unwrap_or_else(|| panic!("no loopback URL in {line:?}"))
        .to_string();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/py/serve_client.py");
    let out = Command::new(python())
        .arg(script)
        .args(["check", &url, "--unnorm-key", "identity"])
        .output()
        .expect("running python");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "serve_client.py check failed:\n{text}");
    eprintln!("{text}");
}

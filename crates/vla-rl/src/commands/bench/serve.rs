//! `vla-rl bench serve`: requests/s of `vla-rl serve` under Python HTTP clients that send back to
//! back (tests/py/serve_client.py, urllib), at each client count, for a server that batches
//! (`--max-batch`, `--batch-window-ms`) and for one that runs one request per forward
//! (`--max-batch 1`). Each server is this binary, started on a free loopback port.

use std::fmt::Write as _;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

use anyhow::{ensure, Context, Result};
use clap::Args;
use serde_json::Value;

use super::{baseline_json, cpu_line, default_python, workspace_path};

#[derive(Args)]
pub struct ServeBenchArgs {
    /// An OpenVLA checkpoint folder; default: a random `tiny` checkpoint written to a
    /// temporary folder.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Concurrent clients, each sending its next request when the last is answered.
    #[arg(long, default_value = "1,16", value_delimiter = ',')]
    pub clients: Vec<usize>,
    /// Seconds each client count is measured for (after one warm-up request).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// The batching server's largest batch and window.
    #[arg(long, default_value_t = 16)]
    pub max_batch: usize,
    #[arg(long, default_value_t = 5.0)]
    pub batch_window_ms: f64,
    /// The servers' intra-op threads (default: libtorch's default).
    #[arg(long)]
    pub threads: Option<i32>,
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Also write the markdown report here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<PathBuf>,
}

/// A running `vla-rl serve`, killed when dropped.
struct Server {
    child: Child,
    url: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start(
    checkpoint: &std::path::Path,
    max_batch: usize,
    window_ms: f64,
    threads: Option<i32>,
) -> Result<Server> {
    let exe = std::env::current_exe().context("this binary's path")?;
    let mut c = Command::new(exe);
    c.args(["serve", "--checkpoint"]).arg(checkpoint).args(["--port", "0", "--max-batch"]);
    c.arg(max_batch.to_string()).arg("--batch-window-ms").arg(window_ms.to_string());
    if let Some(n) = threads {
        c.arg("--threads").arg(n.to_string());
    }
    let mut child =
        c.stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn().context("starting vla-rl serve")?;
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line)?;
    let url = line.split_whitespace().find(|w| w.starts_with("http://")).map(String::from);
    let server = Server { child, url: url.unwrap_or_default() };
    ensure!(!server.url.is_empty(), "vla-rl serve did not start (it printed {line:?})");
    Ok(server)
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

pub fn run(args: ServeBenchArgs) -> Result<()> {
    ensure!(
        !args.clients.is_empty() && args.clients.iter().all(|&c| c >= 1),
        "--clients: counts of at least 1"
    );
    ensure!(args.seconds > 0.0 && args.seconds.is_finite(), "--seconds {}: expected > 0", args.seconds);
    let tmp = tempfile::tempdir()?;
    let checkpoint = match &args.checkpoint {
        Some(dir) => dir.clone(),
        None => {
            let dir = tmp.path().join("tiny");
            openvla::init_random_builtin("tiny", &dir)?;
            dir
        }
    };
    let python = args.python.clone().unwrap_or_else(default_python);
    let script = workspace_path("tests/py/serve_client.py");
    let load_start = load();
    // (label, max batch) -> per client count: the client's JSON.
    let modes = [("one at a time", 1), ("batched", args.max_batch)];
    let mut results: Vec<Vec<Value>> = Vec::new();
    for (label, max_batch) in modes {
        let server = start(&checkpoint, max_batch, args.batch_window_ms, args.threads)?;
        let mut row = Vec::new();
        for &clients in &args.clients {
            let out = Command::new(&python)
                .arg(&script)
                .args(["bench", &server.url, "--clients", &clients.to_string(), "--seconds"])
                .arg(args.seconds.to_string())
                .output()
                .with_context(|| format!("running {}", script.display()))?;
            if !out.status.success() {
                eprintln!("{}", String::from_utf8_lossy(&out.stderr));
            }
            let v = baseline_json(&out, &script)?;
            eprintln!("{label}, {clients} clients: {v}");
            row.push(v);
        }
        results.push(row);
    }
    let mut md = String::new();
    writeln!(
        md,
        "CPU: {}\nload average (1, 5, 15 min): {load_start} at the start, {} at the end\n\
         checkpoint: {}; server intra-op threads: {}; batching: window {} ms, at most {} requests; \
         each client count measured for {} s (Python urllib clients on the same machine)\n",
        cpu_line(),
        load(),
        if args.checkpoint.is_some() { checkpoint.display().to_string() } else { "random `tiny`".into() },
        args.threads.map_or("libtorch's default".to_string(), |n| n.to_string()),
        args.batch_window_ms,
        args.max_batch,
        args.seconds
    )?;
    writeln!(md, "| clients | one at a time (requests/s) | batched (requests/s) | mean batch | batched / one at a time |")?;
    writeln!(md, "|---:|---:|---:|---:|---:|")?;
    for (i, clients) in args.clients.iter().enumerate() {
        let rps = |v: &Value| v["requests_per_s"].as_f64().unwrap_or(f64::NAN);
        let (one, batched) = (&results[0][i], &results[1][i]);
        writeln!(
            md,
            "| {clients} | {:.1} | {:.1} | {:.1} | {:.2}x |",
            rps(one),
            rps(batched),
            batched["mean_batch"].as_f64().unwrap_or(f64::NAN),
            rps(batched) / rps(one)
        )?;
    }
    print!("{md}");
    if let Some(path) = &args.out {
        std::fs::write(path, &md).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

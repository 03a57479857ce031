//! `vla-rl serve`: an action server speaking OpenVLA's deploy REST protocol
//! (`vla-scripts/deploy.py`): `POST /act` with `{"image", "instruction", "unnorm_key"?}`
//! (json-numpy arrays; also `{"encoded": "<that JSON>"}`), answered with the json-numpy action
//! (float64 [7]), greedy as upstream `predict_action`. Concurrent requests share forward passes
//! (`batch`); bad requests get a 4xx and the reason as `{"error": ...}` (docs/EXPORT.md).
//!
//! tiny_http: a small synchronous HTTP/1.1 server (keep-alive, no async runtime). The model runs
//! on one thread, which owns it; handler threads parse requests in parallel and hand them over.

mod batch;
mod wire;

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::IpAddr;
use std::path::PathBuf;
use std::sync::mpsc::{channel, Sender};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{ensure, Context, Result};
use clap::Args;
use openvla::checkpoint::CONFIG_FILE;
use openvla::config::DatasetStats;
use openvla::{ActionTokenizer, LoadOptions, OpenVla, PromptTokenizer, SampleOptions};
use serde_json::json;
use tch::{Device, Tensor};
use tiny_http::{Header, Method, Request, Response, Server};

use super::predict::{parse_device, parse_kind};
use batch::{next_batch, BatchPolicy};
use openvla::checkpoint::{choose_unnorm_key, read_norm_stats};

#[derive(Args)]
pub struct ServeArgs {
    /// An OpenVLA HF checkpoint folder (`vla-rl export --format hf`, a run's `sft/`, a released
    /// checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Address to listen on: loopback by default; 0.0.0.0 exposes the server (no
    /// authentication) to the network.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// 0: any free port (the chosen one is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Compute dtype: f32, bf16 or f16.
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    /// How long the first request of a batch waits for others, in milliseconds.
    #[arg(long, default_value_t = 5.0)]
    pub batch_window_ms: f64,
    /// Most requests in one forward pass (1: one at a time).
    #[arg(long, default_value_t = 16)]
    pub max_batch: usize,
    /// Greedy over the 256 action tokens (the RL actor's head) instead of upstream's full
    /// vocabulary.
    #[arg(long)]
    pub actions_only: bool,
    /// Intra-op threads (default: libtorch's default).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Largest request body accepted, in MB (10^6 bytes).
    #[arg(long, default_value_t = 64.0)]
    pub max_body_mb: f64,
}

/// One request, parsed and checked, waiting for the model.
struct Job {
    request: wire::ActRequest,
    /// The norm_stats key it un-normalises with.
    key: String,
    reply: Sender<Result<Answer, String>>,
}

struct Answer {
    action: Vec<f64>,
    /// Requests in the forward pass that answered it.
    batch: usize,
}

/// The model and what requests are checked against.
struct Model {
    model: OpenVla,
    tokenizer: PromptTokenizer,
    norm_stats: BTreeMap<String, DatasetStats>,
    actions_only: bool,
}

impl Model {
    /// One forward pass (prefill + cached greedy decoding) for every job: images resized each
    /// to the model's size, prompts left-padded to the longest.
    fn act(&self, jobs: &[Job]) -> Result<Vec<Vec<f64>>> {
        let m = &self.model;
        let device = m.device();
        let pixels = jobs
            .iter()
            .map(|j| {
                let im = &j.request.image;
                let t = Tensor::from_slice(&im.pixels).view([1, im.height as i64, im.width as i64, 3]);
                openvla::preprocess_images(
                    &t.to_device(device),
                    m.dims.image_size,
                    m.config.use_fused_vision_backbone,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let pixels = Tensor::cat(&pixels, 0);
        let instructions: Vec<&str> = jobs.iter().map(|j| j.request.instruction.as_str()).collect();
        let prompts = self.tokenizer.encode_batch(&instructions, device)?;
        let opts = SampleOptions { temperature: 0.0, restrict_to_actions: self.actions_only, action_dim: 7 };
        let out = m.sample(&pixels, &prompts, &opts)?;
        let tokens: Vec<i64> = Vec::try_from(out.tokens.to_device(Device::Cpu).flatten(0, 1))?;
        let (first, n_bins) = m.action_token_range();
        let detok = ActionTokenizer::new(first + n_bins, n_bins as usize);
        jobs.iter()
            .zip(tokens.chunks(7))
            .map(|(j, t)| {
                let normalized = detok.decode(t);
                openvla::unnormalize(&normalized, &self.norm_stats[&j.key].action)
                    .with_context(|| format!("norm_stats `{}`", j.key))
            })
            .collect()
    }
}

fn json_header() -> Header {
    Header::from_bytes(&b"Content-Type"[..], &b"application/json"[..]).expect("a valid header")
}

fn error(status: u16, reason: impl std::fmt::Display) -> Response<std::io::Cursor<Vec<u8>>> {
    Response::from_string(json!({ "error": reason.to_string() }).to_string())
        .with_status_code(status)
        .with_header(json_header())
}

/// What the handler threads share.
struct Frontend {
    jobs: Sender<Job>,
    norm_stats_keys: BTreeMap<String, DatasetStats>,
    dir: PathBuf,
    max_body: usize,
}

impl Frontend {
    /// The response to one HTTP request; waits for the model when the request is valid.
    fn respond(&self, rq: &mut Request) -> Response<std::io::Cursor<Vec<u8>>> {
        let path = rq.url().split('?').next().unwrap_or("");
        if path != "/act" {
            return error(404, format!("no route {path}: the server answers POST /act"));
        }
        if *rq.method() != Method::Post {
            return error(405, format!("{} /act: use POST", rq.method()));
        }
        let mut body = Vec::new();
        if let Err(e) = rq.as_reader().take(self.max_body as u64 + 1).read_to_end(&mut body) {
            return error(400, format!("reading the body: {e}"));
        }
        if body.len() > self.max_body {
            return error(413, format!("the body exceeds {} bytes (--max-body-mb)", self.max_body));
        }
        let request = match wire::parse_act(&body) {
            Ok(r) => r,
            Err(e) => return error(400, format!("{e:#}")),
        };
        let key = match choose_unnorm_key(
            &self.norm_stats_keys,
            request.unnorm_key.as_deref(),
            &self.dir,
            "the request's `unnorm_key`",
        ) {
            Ok(k) => k,
            Err(e) => return error(400, format!("{e:#}")),
        };
        let double_encoded = request.double_encoded;
        let (reply, answer) = channel();
        if self.jobs.send(Job { request, key, reply }).is_err() {
            return error(503, "the model thread has stopped");
        }
        match answer.recv() {
            Ok(Ok(a)) => Response::from_string(wire::act_response(&a.action, double_encoded))
                .with_header(json_header())
                .with_header(
                    Header::from_bytes(&b"X-Batch-Size"[..], a.batch.to_string().as_bytes())
                        .expect("a valid header"),
                ),
            Ok(Err(e)) => error(500, e),
            Err(_) => error(503, "the model thread has stopped"),
        }
    }
}

pub fn serve(args: ServeArgs) -> Result<()> {
    let dir = &args.checkpoint;
    ensure!(dir.is_dir(), "checkpoint {}: no such folder", dir.display());
    ensure!(
        dir.join(CONFIG_FILE).is_file(),
        "{} is not an OpenVLA checkpoint folder: no {CONFIG_FILE} (write one with `vla-rl export --format hf`)",
        dir.display()
    );
    ensure!(args.max_batch >= 1, "--max-batch {}: at least 1", args.max_batch);
    ensure!(
        args.batch_window_ms.is_finite() && (0.0..=10_000.0).contains(&args.batch_window_ms),
        "--batch-window-ms {}: expected 0..=10000",
        args.batch_window_ms
    );
    ensure!(
        args.max_body_mb.is_finite() && args.max_body_mb > 0.0,
        "--max-body-mb {}: expected > 0",
        args.max_body_mb
    );
    let device = parse_device(&args.device)?;
    let kind = parse_kind(&args.dtype)?;
    if let Some(n) = args.threads {
        ensure!(n >= 1, "--threads {n}: at least 1");
        tch::set_num_threads(n);
    }
    let norm_stats = read_norm_stats(dir)?;
    ensure!(
        !norm_stats.is_empty(),
        "{} has no norm_stats (config.json `norm_stats` or dataset_statistics.json): cannot un-normalise actions",
        dir.display()
    );
    let ck = openvla::load(dir, LoadOptions { device, kind })
        .with_context(|| format!("loading checkpoint {}", dir.display()))?;
    let tokenizer = ck.tokenizer.with_context(|| format!("{} has no tokenizer.json", dir.display()))?;
    let model =
        Model { model: ck.model, tokenizer, norm_stats: ck.norm_stats, actions_only: args.actions_only };

    let server = Server::http((args.host, args.port))
        .map_err(|e| anyhow::anyhow!("listening on {}:{}: {e}", args.host, args.port))?;
    let server = Arc::new(server);
    let addr = server.server_addr().to_ip().context("the server's address")?;
    let (jobs, queue) = channel::<Job>();
    let frontend = Arc::new(Frontend {
        jobs,
        norm_stats_keys: model.norm_stats.clone(),
        dir: dir.clone(),
        max_body: (args.max_body_mb * 1e6) as usize,
    });
    // Enough handlers that max_batch requests can wait for the model while others are parsed.
    let handlers = (2 * args.max_batch).max(8);
    for _ in 0..handlers {
        let (server, frontend) = (server.clone(), frontend.clone());
        std::thread::spawn(move || {
            while let Ok(mut rq) = server.recv() {
                let response = frontend.respond(&mut rq);
                let _ = rq.respond(response);
            }
        });
    }
    if !addr.ip().is_loopback() {
        eprintln!("serve: listening on {addr}, reachable from the network, without authentication");
    }
    let keys: Vec<&str> = model.norm_stats.keys().map(String::as_str).collect();
    println!(
        "serving {} on http://{addr}/act (batch window {} ms, max batch {}; unnorm keys: {})",
        dir.display(),
        args.batch_window_ms,
        args.max_batch,
        keys.join(", ")
    );
    std::io::stdout().flush()?;
    let policy = BatchPolicy {
        window: Duration::from_secs_f64(args.batch_window_ms / 1e3),
        max_batch: args.max_batch,
    };
    run_model(&model, &queue, policy);
    Ok(())
}

/// The model thread: batches until every handler is gone.
fn run_model(model: &Model, queue: &std::sync::mpsc::Receiver<Job>, policy: BatchPolicy) {
    while let Some(batch) = next_batch(queue, policy) {
        let n = batch.len();
        match model.act(&batch) {
            Ok(actions) => {
                for (job, action) in batch.into_iter().zip(actions) {
                    let _ = job.reply.send(Ok(Answer { action, batch: n }));
                }
            }
            Err(e) => {
                let e = format!("inference failed: {e:#}");
                eprintln!("serve: {e}");
                for job in batch {
                    let _ = job.reply.send(Err(e.clone()));
                }
            }
        }
    }
}

//! Times the tiny model's batched prefill and decode on CPU: `cargo run --release -p openvla --example bench_tiny [B] [threads]`.
use std::time::Instant;

use openvla::checkpoint::{init_random_builtin, load, LoadOptions};
use openvla::{preprocess_images, SampleOptions};
use tch::{Device, Kind, Tensor};

fn main() -> anyhow::Result<()> {
    let b: i64 = std::env::args().nth(1).map_or(16, |s| s.parse().unwrap());
    if let Some(t) = std::env::args().nth(2) {
        tch::set_num_threads(t.parse()?);
    }
    let dir = std::env::temp_dir().join(format!("openvla-bench-tiny-{}", std::process::id()));
    init_random_builtin("tiny", &dir)?;
    let ck = load(&dir, LoadOptions::default())?;
    let tok = ck.tokenizer.as_ref().unwrap();
    let instr: Vec<String> =
        (0..b).map(|i| format!("pick up the black bowl number {i} and place it on the plate")).collect();
    let batch = tok.encode_batch(&instr, Device::Cpu)?;
    let img = Tensor::randint(256, [b, 64, 64, 3], (Kind::Uint8, Device::Cpu));
    let pv = preprocess_images(&img, 64, true)?;
    println!("threads {}, prompt len {}", tch::get_num_threads(), batch.input_ids.size()[1]);
    for _ in 0..3 {
        let t = Instant::now();
        let v = tch::no_grad(|| ck.model.vision_backbone.forward(&pv))?;
        let tv = t.elapsed();
        let t = Instant::now();
        let _ = tch::no_grad(|| ck.model.projector.forward(&v));
        let tp = t.elapsed();
        let t = Instant::now();
        ck.model.sample(&pv, &batch, &SampleOptions { action_dim: 1, ..Default::default() })?;
        let t1 = t.elapsed();
        let t = Instant::now();
        ck.model.sample(&pv, &batch, &SampleOptions::default())?;
        let t7 = t.elapsed();
        let t = Instant::now();
        let s = ck.model.sample(&pv, &batch, &SampleOptions::default())?;
        ck.model
            .score(&pv, &batch, &s.tokens, &SampleOptions::default())?
            .log_probs
            .sum(Kind::Float)
            .backward();
        let ts = t.elapsed();
        println!("B={b}: vision {tv:?}, projector {tp:?}, prefill {t1:?}, prefill+6 decode {t7:?}, sample+score+backward {ts:?}");
    }
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

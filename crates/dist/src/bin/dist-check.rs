//! The collectives checked on a real process group, one mode per run (run by
//! `crates/dist/tests/torchrun.rs` under `torchrun --nproc-per-node 2 --no-python`):
//!
//! - `dist-check collectives OUT`: sums and means of known tensors of several kinds across
//!   bucket boundaries (and one non-contiguous tensor), broadcast from rank 1, the f64
//!   statistics, all-gather, barrier, checksums; writes `OUT/rank-K.txt` = "ok ..." (with the
//!   launcher and the rank's place) or panics.
//! - `dist-check kill OUT`: after one all-reduce works, rank 1 leaves abruptly (`_exit(0)`, no
//!   clean-up); rank 0's next all-reduce must fail within the timeout: it writes the error and
//!   the seconds it took to `OUT/rank-0.txt`.
//!
//! - `dist-check hang OUT`: rank 1 stays alive but stops taking part (sleeps past the
//!   timeout); rank 0's all-reduce must fail once the timeout has passed, not hang.
//!
//! The timeout is `DIST_CHECK_TIMEOUT_S` (default 10 s).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{ensure, Context, Result};
use dist::{checksum, Options, ProcessGroup, ReduceOp, World};
use tch::{nn, Device, Kind, Tensor};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (mode, out) = match &args[1..] {
        [mode, out] => (mode.as_str(), PathBuf::from(out)),
        _ => anyhow::bail!("usage: dist-check collectives|kill|hang OUT_DIR"),
    };
    let world = World::from_env()?;
    ensure!(world.is_distributed(), "run under torchrun with 2 or more processes");
    let timeout_s: u64 =
        std::env::var("DIST_CHECK_TIMEOUT_S").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
    // Small buckets, so a few tensors cross bucket boundaries.
    let options = Options {
        timeout: Duration::from_secs(timeout_s),
        stage_timeout: Duration::from_secs(4 * timeout_s),
        bucket_bytes: 64,
        device: Device::Cpu,
    };
    let group = ProcessGroup::new(&world, options)?;
    let report = out.join(format!("rank-{}.txt", world.rank));
    match mode {
        "collectives" => {
            let summary = collectives(&group)?;
            // Which launcher's variables made this world, and its place on the node.
            let place = format!(
                "launcher={:?} rank={}/{} local_rank={}/{}",
                world.launcher, world.rank, world.world_size, world.local_rank, world.local_world_size
            );
            std::fs::write(&report, format!("ok {summary} {place}\n"))?;
        }
        "kill" | "hang" => {
            group.all_reduce_sum(&[Tensor::ones([4], (Kind::Float, Device::Cpu))])?;
            if world.rank == 1 {
                if mode == "hang" {
                    std::thread::sleep(Duration::from_secs(timeout_s + 5));
                }
                // Gone without a word: no destroy_process_group, no destructor.
                unsafe { libc::_exit(0) };
            }
            std::thread::sleep(Duration::from_millis(500));
            let started = Instant::now();
            let result = group.all_reduce_sum(&[Tensor::ones([4], (Kind::Float, Device::Cpu))]);
            let secs = started.elapsed().as_secs_f64();
            let text = match result {
                Ok(()) => "no error\n".to_string(),
                Err(e) => format!("error after {secs:.2} s: {e:#}\n"),
            };
            std::fs::write(&report, text)?;
        }
        other => anyhow::bail!("unknown mode {other:?}"),
    }
    Ok(())
}

fn values(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).reshape([-1])).expect("a tensor")
}

fn collectives(group: &ProcessGroup) -> Result<String> {
    let (rank, w) = (group.rank() as f64, group.world_size() as f64);
    // Σ_k (k + 1) over the ranks.
    let rank_sum = w * (w + 1.0) / 2.0;
    let base = |kind: Kind, n: i64| Tensor::arange(n, (Kind::Double, Device::Cpu)).to_kind(kind);
    let kinds = [Kind::Float, Kind::Double, Kind::BFloat16, Kind::Int64, Kind::Int, Kind::Float];
    let sizes = [10i64, 3, 40, 5, 1, 33];
    let tensors: Vec<Tensor> =
        kinds.iter().zip(sizes).map(|(&k, n)| (base(k, n) * (rank + 1.0)).to_kind(k)).collect();
    // A non-contiguous tensor and a 0-d one, packed like the rest.
    let transposed = (Tensor::arange(6, (Kind::Float, Device::Cpu)).view([2, 3]) * (rank + 1.0)).tr();
    let scalar = Tensor::from(rank + 1.0).to_kind(Kind::Float);
    let mut all: Vec<Tensor> = tensors.iter().map(|t| t.shallow_clone()).collect();
    all.push(transposed.shallow_clone());
    all.push(scalar.shallow_clone());
    let before = group.collectives();
    group.all_reduce_sum(&all)?;
    let buckets = group.collectives() - before;
    // Float: 10 + 33 + 6 + 1 floats of 4 bytes in 64-byte buckets; the others one each at least.
    ensure!(buckets >= 6, "expected several buckets, got {buckets}");
    for ((t, &k), n) in tensors.iter().zip(&kinds).zip(sizes) {
        let expected: Vec<f64> = values(&base(k, n)).iter().map(|v| v * rank_sum).collect();
        ensure!(values(t) == expected, "sum of {k:?}[{n}]: {:?} != {expected:?}", values(t));
    }
    let expected_t: Vec<f64> = values(&Tensor::arange(6, (Kind::Float, Device::Cpu)).view([2, 3]).tr())
        .iter()
        .map(|v| v * rank_sum)
        .collect();
    ensure!(values(&transposed) == expected_t, "non-contiguous sum {:?}", values(&transposed));
    ensure!(values(&scalar) == [rank_sum], "0-d sum {:?}", values(&scalar));

    // Mean of floats: (Σ_k (k + 1) x) / W.
    let m = Tensor::arange(20, (Kind::Float, Device::Cpu)) * (rank + 1.0);
    group.all_reduce_mean(&[m.shallow_clone()])?;
    let expected: Vec<f64> = (0..20).map(|i| i as f64 * rank_sum / w).collect();
    ensure!(values(&m) == expected, "mean {:?}", values(&m));
    ensure!(group.all_reduce_mean(&[Tensor::ones([2], (Kind::Int64, Device::Cpu))]).is_err(), "mean of ints");

    // Broadcast from rank 1: everyone ends with rank 1's values.
    let b: Vec<Tensor> =
        (0..3).map(|i| Tensor::full([7 + i], rank * 10.0 + i as f64, (Kind::Float, Device::Cpu))).collect();
    group.broadcast(&b, 1)?;
    for (i, t) in b.iter().enumerate() {
        ensure!(values(t).iter().all(|&v| v == 10.0 + i as f64), "broadcast {i}: {:?}", values(t));
    }

    // Statistics.
    let mut s = [rank, 1.0, -rank];
    group.all_reduce_f64(&mut s, ReduceOp::Sum)?;
    ensure!(s == [w * (w - 1.0) / 2.0, w, -w * (w - 1.0) / 2.0], "f64 sum {s:?}");
    let mut mx = [rank, -rank];
    group.all_reduce_f64(&mut mx, ReduceOp::Max)?;
    ensure!(mx == [w - 1.0, 0.0], "f64 max {mx:?}");
    let mut mn = [rank];
    group.all_reduce_f64(&mut mn, ReduceOp::Min)?;
    ensure!(mn == [0.0], "f64 min {mn:?}");

    let gathered = group.all_gather_bytes(format!("rank-{rank}").as_bytes())?;
    let expected: Vec<Vec<u8>> = (0..group.world_size()).map(|k| format!("rank-{k}").into_bytes()).collect();
    ensure!(gathered == expected, "all_gather {gathered:?}");
    group.barrier()?;
    // Rank 0 works alone for longer than the collectives' timeout; the others wait it out.
    if group.rank() == 0 {
        std::thread::sleep(group.options().timeout + Duration::from_secs(1));
    }
    group.wait_for_stage("rank 0's long stage")?;

    // Checksums: equal seeds agree; a rank with other weights is caught.
    let vs = |seed| {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let _ = nn::linear(vs.root() / "l", 4, 3, Default::default());
        vs
    };
    group.ensure_same(checksum(&vs(7)), "the same weights")?;
    let differ = group.ensure_same(checksum(&vs(7 + group.rank() as i64)), "different weights");
    let message = format!("{:#}", differ.err().context("different weights passed the check")?);
    ensure!(message.contains("disagree on different weights"), "{message}");
    Ok(format!("buckets={buckets} collectives={}", group.collectives()))
}

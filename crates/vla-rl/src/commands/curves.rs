//! `vla-rl curves`: learning curves of run folders in one PNG (rollout success vs env steps,
//! pooled with Wilson intervals, and held-out success before/after RL).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

#[derive(Args)]
pub struct CurvesArgs {
    /// LABEL=RUN_DIR (repeatable), e.g. --run sparse=runs/exp11; runs given the same label (an
    /// arm's seeds) pool into one curve.
    #[arg(long = "run", value_name = "LABEL=DIR", required = true)]
    runs: Vec<String>,
    #[arg(long)]
    out: PathBuf,
    /// Iterations pooled per point.
    #[arg(long, default_value_t = 10)]
    window: usize,
    /// Also print, per run and per arm, the env steps to this rollout success (0-1): the end of
    /// the first window reaching it, as the sweep report counts them.
    #[arg(long)]
    threshold: Option<f64>,
}

pub fn run(args: CurvesArgs) -> Result<()> {
    let runs = args
        .runs
        .iter()
        .map(|r| {
            // The last '=': labels may hold one ("lambda=0.5").
            let (label, dir) =
                r.rsplit_once('=').ok_or_else(|| anyhow::anyhow!("--run {r:?}: expected LABEL=RUN_DIR"))?;
            Ok((label.to_string(), PathBuf::from(dir)))
        })
        .collect::<Result<Vec<_>>>()?;
    if let Some(t) = args.threshold {
        anyhow::ensure!((0.0..=1.0).contains(&t), "--threshold {t}: expected a success rate in 0-1");
    }
    let arms = experiments::curves::plot_runs(&runs, args.window, &args.out)?;
    match args.threshold {
        Some(t) => print!("{}", experiments::curves::threshold_table(&arms, t, args.window)),
        None => {
            for c in arms.iter().map(|a| &a.pooled) {
                let last = c.points.last().map_or(0.0, |p| p.1);
                let held: Vec<String> = c.held_out.iter().map(|h| format!("{:.1}%", 100.0 * h.1)).collect();
                println!("{:<16} last window {:.1}%  held-out {}", c.label, 100.0 * last, held.join(" -> "));
            }
        }
    }
    println!("written: {}", args.out.display());
    Ok(())
}

//! `vla-rl curves`: learning curves of run folders in one PNG (rollout success vs env steps,
//! pooled with Wilson intervals, and held-out success before/after RL).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

#[derive(Args)]
pub struct CurvesArgs {
    /// LABEL=RUN_DIR (repeatable), e.g. --run sparse=runs/exp11.
    #[arg(long = "run", value_name = "LABEL=DIR", required = true)]
    runs: Vec<String>,
    #[arg(long)]
    out: PathBuf,
    /// Iterations pooled per point.
    #[arg(long, default_value_t = 10)]
    window: usize,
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
    for c in experiments::curves::plot_runs(&runs, args.window, &args.out)? {
        let last = c.points.last().map_or(0.0, |p| p.1);
        let held: Vec<String> = c.held_out.iter().map(|h| format!("{:.1}%", 100.0 * h.1)).collect();
        println!("{:<16} last window {:.1}%  held-out {}", c.label, 100.0 * last, held.join(" -> "));
    }
    println!("written: {}", args.out.display());
    Ok(())
}

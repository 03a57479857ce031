//! `vla-rl demos`: the main job's first stage alone (`train::run` up to the demonstrations), and
//! `vla-rl demos import-libero`: LIBERO's own demonstration files into a demonstrations folder.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{ensure, Result};
use clap::{Args, Subcommand};
use openvla::checkpoint::STATS_FILE;
use openvla::config::DatasetStats;
use serde_json::json;
use trainer::run::atomic;

use super::train::TrainArgs;

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct DemosArgs {
    #[command(subcommand)]
    pub command: Option<DemosCommand>,
    #[command(flatten)]
    pub train: TrainArgs,
}

#[derive(Subcommand)]
pub enum DemosCommand {
    /// Convert LIBERO's HDF5 demonstration files (LIBERO's originals or OpenVLA's no-noops
    /// regeneration, `<bddl name>_demo.hdf5`) into a demonstrations folder for `--set
    /// demos.dir=OUT`, with the action statistics SFT tokenizes with (dataset_statistics.json).
    ImportLibero(ImportLiberoArgs),
}

#[derive(Args)]
pub struct ImportLiberoArgs {
    /// LIBERO demo files, or folders of them (searched recursively for *.hdf5).
    #[arg(required = true, value_name = "HDF5_FILE_OR_DIR")]
    pub paths: Vec<PathBuf>,
    /// The demonstrations folder to write (must not hold one yet).
    #[arg(long)]
    pub out: PathBuf,
    /// Image side the frames are resized to: the run's env.image_size.
    #[arg(long, default_value_t = 224)]
    pub image_size: u32,
    /// The frames as the env shows them to the policy under this protocol (the run's
    /// env.libero_protocol): openvla, openvla_center_crop or native (envs/README.md).
    #[arg(long, default_value = "openvla", value_parser = parse_protocol)]
    pub libero_protocol: rollout::LiberoProtocol,
}

fn parse_protocol(s: &str) -> Result<rollout::LiberoProtocol, String> {
    serde_json::from_value(serde_json::Value::String(s.to_string()))
        .map_err(|_| format!("`{s}`: expected openvla, openvla_center_crop or native"))
}

pub fn import_libero(args: ImportLiberoArgs) -> Result<()> {
    let out = &args.out;
    ensure!(
        !out.join("index.json").exists(),
        "{} already holds demonstrations (index.json); choose another --out or remove it",
        out.display()
    );
    ensure!(
        (8..=trainer::config::MAX_IMAGE_SIZE).contains(&args.image_size),
        "--image-size {}: expected 8..={}",
        args.image_size,
        trainer::config::MAX_IMAGE_SIZE
    );
    let mut episodes = 0;
    atomic::folder(out, |tmp| {
        episodes =
            rollout::tasks::import_libero_demos(&args.paths, tmp, args.image_size, args.libero_protocol)?;
        // The statistics SFT computes from the same folder (`DemoSet::action_stats`), written as
        // OpenVLA's dataset_statistics.json, under the key the SFT policy will carry.
        let (action, transitions, trajectories) = trainer::demos::folder_action_stats(tmp)?;
        let extra = BTreeMap::from([
            ("num_transitions".to_string(), json!(transitions)),
            ("num_trajectories".to_string(), json!(trajectories)),
        ]);
        let stats =
            BTreeMap::from([(trainer::unnorm::TRAINER_KEY.to_string(), DatasetStats { action, extra })]);
        atomic::write(&tmp.join(STATS_FILE), serde_json::to_string_pretty(&stats)?)
    })?;
    println!("imported {episodes} episodes into {}", out.display());
    let protocol = match args.libero_protocol {
        rollout::LiberoProtocol::Openvla => String::new(),
        p => format!(" --set env.libero_protocol='\"{}\"'", p.as_str()),
    };
    println!(
        "train on them: vla-rl --tasks TASKS --set demos.dir={:?} --set env.image_size={}{protocol}",
        out.display().to_string(),
        args.image_size
    );
    Ok(())
}

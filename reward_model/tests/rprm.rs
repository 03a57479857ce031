//! The RPRM learns progress that the image shows, saves and loads to the same scores.

use reward_model::train::{train, validate, LabelledEpisode, RprmTrainConfig, TrainSettings};
use reward_model::Rprm;
use tch::{Device, Kind, Tensor};

/// Episodes whose frames brighten with progress (plus pixel noise): what a progress model on a
/// frozen random vision tower can read, so learning is the only thing under test.
fn episodes(n: usize, seed: i64, success: bool) -> Vec<LabelledEpisode> {
    tch::manual_seed(seed);
    (0..n)
        .map(|k| {
            let len = 12 + (k % 5);
            let targets: Vec<f32> =
                (0..len).map(|t| t as f32 / (len - 1) as f32 * if success { 1.0 } else { 0.4 }).collect();
            let level = Tensor::from_slice(&targets).view([-1, 1, 1, 1]) * 200.0 + 20.0;
            let noise = Tensor::randn([len as i64, 64, 64, 3], (Kind::Float, Device::Cpu)) * 8.0;
            let images = (level + noise).clamp(0.0, 255.0).to_kind(Kind::Uint8);
            LabelledEpisode {
                name: format!("synthetic/{k}"),
                instruction: "pick up the blue can and lift it".into(),
                success,
                images,
                targets,
            }
        })
        .collect()
}

#[test]
fn rprm_learns_progress_and_round_trips_through_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let vlm = dir.path().join("vlm");
    openvla::init_random_builtin("tiny", &vlm).unwrap();
    let shape = RprmTrainConfig { head_mlp_dim: 64, lora_rank: 8, lora_alpha: 16.0, ..Default::default() };
    let mut rprm = Rprm::from_vlm(&vlm, Device::Cpu, &shape, 0).unwrap();
    let mut data = episodes(24, 1, true);
    data.extend(episodes(8, 2, false));
    let held_out = {
        let mut v = episodes(6, 3, true);
        v.extend(episodes(6, 4, false));
        v
    };
    let before = validate(&mut rprm, &held_out).unwrap();
    let settings = TrainSettings { steps: 150, batch_size: 32, lr: 1e-3, seed: 0 };
    let losses = train(&mut rprm, &data, &settings, &dist::ProcessGroup::single()).unwrap();
    let after = validate(&mut rprm, &held_out).unwrap();
    assert!(
        losses.last().unwrap() < &losses[0],
        "loss did not fall: {} -> {}",
        losses[0],
        losses.last().unwrap()
    );
    assert!(after.mse < before.mse / 2.0, "MSE {} -> {}", before.mse, after.mse);
    assert!(after.spearman_label > 0.9, "Spearman {}", after.spearman_label);
    assert!(
        after.failure_lower_fraction.unwrap() > 0.8,
        "failed episodes not lower: {:?}",
        after.mean_by_step_failure
    );

    let saved = dir.path().join("rprm");
    rprm.save(&saved, serde_json::json!({"test": true})).unwrap();
    let mut loaded = Rprm::load(&saved, Device::Cpu).unwrap();
    let frames = &held_out[0];
    let instr = vec![frames.instruction.as_str(); frames.len()];
    let a = rprm.score(&frames.images, &instr).unwrap();
    let b = loaded.score(&frames.images, &instr).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
    }
}

#[test]
fn a_folder_that_is_not_an_rprm_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let err = Rprm::load(dir.path(), Device::Cpu).err().unwrap();
    assert!(format!("{err:#}").contains("not an RPRM folder"), "{err:#}");
}

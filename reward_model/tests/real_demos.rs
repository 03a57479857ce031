//! The labels on demonstrations recorded by `vla_rl_envs.record` (tests/data/README.md): four
//! successes (lift_blue_can, put_red_cube_on_plate) and one failed lift.

use std::path::Path;

use reward_model::{label_episode, EpisodeLabels, LabelConfig};
use rollout::demos::{DemoEpisode, DemoIndex};

fn load() -> Vec<(DemoEpisode, EpisodeLabels)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/demos");
    let index = DemoIndex::load(&dir).unwrap();
    (0..index.episodes.len())
        .map(|i| {
            let ep = index.episode(i).unwrap();
            let labels = label_episode(&ep, &LabelConfig::default()).unwrap();
            (ep, labels)
        })
        .collect()
}

fn ones(v: &[f32]) -> Vec<usize> {
    (0..v.len()).filter(|&t| v[t] == 1.0).collect()
}

#[test]
fn recorded_demos_get_sensible_labels() {
    let all = load();
    assert_eq!(all.len(), 5);
    for (ep, l) in &all {
        let name = ep.path.display();
        assert_eq!(ep.image_shape[1..], [8, 8, 3], "{name}");
        assert!(l.progress.windows(2).all(|w| w[0] <= w[1]), "{name}: {:?}", l.progress);
        assert!(l.progress.iter().all(|v| (0.0..=1.0).contains(v)), "{name}");
        assert_eq!(*l.progress.last().unwrap() == 1.0, ep.metadata.success, "{name}");
        assert_eq!(l.progress[0], 0.0, "{name}");
        // The layout envs/README.md documents: fingers are proprio[6..8], and the commanded
        // gripper shows in them one step later (closed on an object: ~2 cm each, open 4.5 cm).
        let proprio = ep.proprio.as_ref().unwrap();
        for (t, row) in proprio.iter().enumerate().skip(1) {
            let fingers = row[6] + row[7];
            let closed = l.gripper_closed[t - 1];
            assert!(if closed { fingers < 0.06 } else { fingers > 0.08 }, "{name} step {t}: {fingers}");
        }
    }
    let by_path = |p: &str| all.iter().find(|(e, _)| e.path.ends_with(p)).unwrap();

    // lift: one close, no keyframe (the slow-down before the grasp is the close itself).
    let (_, lift) = by_path("lift_blue_can/0000.safetensors");
    assert_eq!((lift.events.as_slice(), lift.keyframes.as_slice()), (&[8][..], &[][..]));
    assert_eq!(ones(&lift.milestone), [9, 10, 11, 13, 14, 15]);
    assert!((lift.progress[8] - 0.5).abs() < 1e-6);

    // put on plate: close and release, and keyframes at the stop above the cube before the
    // descent (9) and at the top of the lift before the carry (24).
    let (_, place) = by_path("put_red_cube_on_plate/0000.safetensors");
    assert_eq!(place.events, [13, 29]);
    assert_eq!(place.keyframes, [9, 24]);
    assert!((place.progress[9] - 0.2).abs() < 1e-6 && (place.progress[24] - 0.6).abs() < 1e-6);

    // The failed lift grasped at 11 but never lifted: progress flat at the end, below half.
    let (ep, failed) = by_path("failed/lift_blue_can_0002.safetensors");
    assert!(!ep.metadata.success);
    assert_eq!(failed.events, [11]);
    let end = *failed.progress.last().unwrap();
    assert!(end > 0.0 && end < LabelConfig::default().failure_scale as f32, "{end}");
    assert_eq!(ones(&failed.milestone), [12, 13, 14]);
}

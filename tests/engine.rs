//! The rollout engine against the built-in suite: batched stepping, auto-reset, faults, bad input.

use std::time::Duration;

use rollout::{OutOfRange, ResetSpec, VecEnv, VecEnvConfig};

const LIFT: &str = "tabletop_goal/lift_blue_can";
const PLACE: &str = "tabletop_spatial/pick_left_bowl_to_plate";

fn config(tasks: &[&str], workers: usize) -> VecEnvConfig {
    let mut config = VecEnvConfig::new(tasks.iter().map(|t| t.to_string()).collect(), 32, workers);
    // Test binaries cannot serve as workers: use the real program.
    config.worker_exe = Some(env!("CARGO_BIN_EXE_vla-rl").into());
    config
}

fn spec(task: &str, init_state: u32) -> ResetSpec {
    ResetSpec { task: task.to_string(), init_state: Some(init_state), seed: 0 }
}

fn task_of(env: &VecEnv, i: usize) -> String {
    env.task(i).to_string()
}

#[test]
fn steps_a_batch_deterministically_and_resets_at_the_episode_limit() {
    let mut env = VecEnv::new(config(&[LIFT, LIFT, LIFT, PLACE], 2)).unwrap();
    assert_eq!(env.worker_pids().len(), 2);
    let first = [spec(LIFT, 3), spec(LIFT, 3), spec(LIFT, 4), spec(PLACE, 0)];
    env.reset(&first).unwrap();
    // Same task and init state in different workers: identical pixels. Another state: different.
    assert_eq!(env.obs(0).image, env.obs(1).image);
    assert_ne!(env.obs(0).image, env.obs(2).image);
    assert_eq!(env.obs(0).image.len(), 32 * 32 * 3);
    assert!(!env.obs(0).proprio.is_empty());
    let limit = env.max_steps(0);
    assert!(limit > 1 && env.instruction(0).contains("blue can"), "{}", env.instruction(0));

    let next = [spec(LIFT, 7), spec(LIFT, 7), spec(LIFT, 7), spec(PLACE, 1)];
    let still = [[0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]; 4];
    let mut before_end = Vec::new();
    for step in 1..=limit {
        if step == limit {
            before_end = env.obs(0).image.to_vec();
        }
        let out = env.step(&still, &next).unwrap();
        assert_eq!(out[0], out[1], "identical envs diverged at step {step}");
        let ended = step == limit;
        assert_eq!(out[0].reset, ended, "step {step}: {:?}", out[0]);
        assert_eq!(out[0].episode_step, step);
        if ended {
            // Doing nothing never succeeds: the episode is cut by the limit, not terminated.
            assert!(out[0].truncated && !out[0].terminated && !out[0].success);
            assert!(out[0].fault.is_none());
        }
    }
    // Auto-reset: the live observation is the next episode's start; the final one is kept.
    assert_ne!(env.final_obs(0).image, env.obs(0).image);
    assert_ne!(env.final_obs(0).image, &before_end[..], "final obs is the post-step frame");
    let mut fresh = VecEnv::new(config(&[LIFT], 1)).unwrap();
    fresh.reset(&[spec(LIFT, 7)]).unwrap();
    assert_eq!(fresh.obs(0).image, env.obs(0).image, "auto-reset did not start init state 7");
    assert_eq!(env.stats().lost_episodes, 0);
}

/// The split step (one worker's envs at a time, as the overlapped rollout does) gives what
/// `step` gives, and misuse is an error naming the group.
#[test]
fn stepping_the_groups_one_at_a_time_matches_a_whole_step() {
    let tasks = [LIFT, PLACE, LIFT, PLACE];
    let (mut whole, mut split) =
        (VecEnv::new(config(&tasks, 2)).unwrap(), VecEnv::new(config(&tasks, 2)).unwrap());
    assert_eq!(split.groups(), [0..2, 2..4]);
    let first = [spec(LIFT, 1), spec(PLACE, 2), spec(LIFT, 3), spec(PLACE, 4)];
    whole.reset(&first).unwrap();
    split.reset(&first).unwrap();
    let next = [spec(LIFT, 5), spec(PLACE, 6), spec(LIFT, 7), spec(PLACE, 8)];
    let act = |k: usize| {
        [0.3f32 * (k as f32 - 1.5), 0.2, -0.5, 0.0, 0.0, 0.1, if k.is_multiple_of(2) { 1.0 } else { -1.0 }]
    };
    let actions: Vec<[f32; 7]> = (0..4).map(act).collect();
    for step in 0..3 {
        let want = whole.step(&actions, &next).unwrap();
        split.send_step(1, &actions[2..], &next[2..]).unwrap();
        split.send_step(0, &actions[..2], &next[..2]).unwrap();
        let err = split.send_step(0, &actions[..2], &next[..2]).unwrap_err().to_string();
        assert!(err.contains("group 0") && err.contains("in flight"), "{err}");
        let mut got = split.recv_step(0).unwrap();
        got.extend(split.recv_step(1).unwrap());
        assert_eq!(got, want, "step {step}");
        for i in 0..4 {
            assert_eq!(split.obs(i).image, whole.obs(i).image, "env {i} after step {step}");
        }
    }
    assert!(split.recv_step(1).unwrap_err().to_string().contains("no step in flight"));
    assert!(split.send_step(2, &actions[..2], &next[..2]).unwrap_err().to_string().contains("2 groups"));
    let err = split.send_step(0, &actions[..1], &next[..1]).unwrap_err().to_string();
    assert!(err.contains("1 actions for the 2 environments stepped in group 0"), "{err}");
}

/// Stepping some envs of a group (a rollout whose envs idle after their first episode) steps
/// exactly those, as a whole step would, and leaves the others where they were.
#[test]
fn stepping_some_envs_of_a_group_leaves_the_others_alone() {
    let tasks = [LIFT, PLACE, LIFT, PLACE];
    let (mut whole, mut some) =
        (VecEnv::new(config(&tasks, 2)).unwrap(), VecEnv::new(config(&tasks, 2)).unwrap());
    let first = [spec(LIFT, 1), spec(PLACE, 2), spec(LIFT, 3), spec(PLACE, 4)];
    whole.reset(&first).unwrap();
    some.reset(&first).unwrap();
    let next = [spec(LIFT, 5), spec(PLACE, 6), spec(LIFT, 7), spec(PLACE, 8)];
    let actions: Vec<[f32; 7]> = (0..4).map(|k| [0.4, -0.2 * k as f32, 0.3, 0.0, 0.0, 0.0, 1.0]).collect();
    let before: Vec<Vec<u8>> = (0..4).map(|i| some.obs(i).image.to_vec()).collect();
    for step in 0..3 {
        let want = whole.step(&actions, &next).unwrap();
        some.send_step_of(0, &[1], &actions[1..2], &next[1..2]).unwrap();
        some.send_step_of(1, &[2, 3], &actions[2..], &next[2..]).unwrap();
        assert_eq!(some.recv_step(0).unwrap(), want[1..2], "step {step}");
        assert_eq!(some.recv_step(1).unwrap(), want[2..], "step {step}");
        assert_eq!(some.obs(0).image, &before[0][..], "env 0 was not stepped, yet changed");
        for i in 1..4 {
            assert_eq!(some.obs(i).image, whole.obs(i).image, "env {i} after step {step}");
        }
    }
    some.send_step_of(0, &[], &[], &[]).unwrap();
    assert_eq!(some.recv_step(0).unwrap(), vec![]);
    for bad in [&[1usize, 0][..], &[2], &[0, 0]] {
        let err = some.send_step_of(0, bad, &actions[..bad.len()], &next[..bad.len()]).unwrap_err();
        assert!(err.to_string().contains("not ascending envs of group 0"), "{bad:?}: {err}");
    }
}

#[test]
fn a_worker_killed_mid_stepping_is_restarted_and_its_episodes_reported_lost() {
    let mut env = VecEnv::new(config(&[LIFT, LIFT, PLACE, PLACE], 2)).unwrap();
    let specs: Vec<ResetSpec> = (0..4).map(|i| spec(&task_of(&env, i), i as u32)).collect();
    env.reset(&specs).unwrap();
    let victim = env.worker_pids()[0];
    let killer = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        // SAFETY: plain syscall on a child process id.
        unsafe { libc::kill(victim as i32, libc::SIGKILL) };
    });
    let action = [[0.1f32, 0.0, -0.1, 0.0, 0.0, 0.0, 1.0]; 4];
    let mut faulted = Vec::new();
    // Step until the kill lands (a step count would race the killer on a fast, idle machine).
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while std::time::Instant::now() < deadline {
        let out = env.step(&action, &specs).unwrap();
        for (i, s) in out.iter().enumerate() {
            if let Some(reason) = &s.fault {
                assert!(s.truncated && s.reset && !s.terminated, "{s:?}");
                assert!(reason.contains("worker 0"), "{reason}");
                faulted.push(i);
            }
        }
        if !faulted.is_empty() && env.stats().worker_restarts > 0 {
            break;
        }
    }
    killer.join().unwrap();
    assert_eq!(faulted, vec![0, 1], "the killed worker's two envs end as faults, the others go on");
    assert_eq!(env.stats().worker_restarts, 1);
    assert_eq!(env.stats().lost_episodes, 2);
    assert_ne!(env.worker_pids()[0], victim);
    // The restarted worker runs its envs again from their next-episode specs.
    let out = env.step(&action, &specs).unwrap();
    assert!(out.iter().all(|s| s.fault.is_none()), "{out:?}");
    assert!(out.iter().take(2).all(|s| s.episode_step == 1));
}

#[test]
fn a_hung_worker_is_killed_at_the_deadline_and_restarted() {
    let mut config = config(&[LIFT, PLACE], 2);
    config.step_timeout = Duration::from_secs(3);
    let mut env = VecEnv::new(config).unwrap();
    let specs = [spec(LIFT, 0), spec(PLACE, 0)];
    env.reset(&specs).unwrap();
    env.inject_hang(1).unwrap();
    let out = env.step(&[[0.0; 7]; 2], &specs).unwrap();
    assert!(out[0].fault.is_none());
    let reason = out[1].fault.as_deref().expect("the hung worker's env reports a fault");
    assert!(reason.contains("did not answer in time"), "{reason}");
    assert_eq!(env.stats().worker_restarts, 1);
    assert!(env.step(&[[0.0; 7]; 2], &specs).unwrap().iter().all(|s| s.fault.is_none()));
}

#[test]
fn bad_actions_are_rejected_naming_the_env_and_value_or_clipped_when_asked() {
    let mut env = VecEnv::new(config(&[LIFT, PLACE], 1)).unwrap();
    let specs = [spec(LIFT, 0), spec(PLACE, 0)];
    env.reset(&specs).unwrap();
    let mut actions = [[0.0f32; 7]; 2];
    actions[1][3] = f32::NAN;
    let err = env.step(&actions, &specs).unwrap_err().to_string();
    assert!(err.contains("env 1") && err.contains("action[3] is NaN") && err.contains(PLACE), "{err}");
    actions[1][3] = 1.5;
    let err = env.step(&actions, &specs).unwrap_err().to_string();
    assert!(err.contains("env 1") && err.contains("1.5") && err.contains("outside [-1, 1]"), "{err}");

    let mut clipping = config(&[LIFT], 1);
    clipping.out_of_range = OutOfRange::Clip;
    let mut env = VecEnv::new(clipping).unwrap();
    env.reset(&specs[..1]).unwrap();
    assert!(env.step(&[[5.0, -5.0, 0.0, 0.0, 0.0, 0.0, 2.0]], &specs[..1]).is_ok());
}

#[test]
fn unknown_tasks_and_suites_list_the_valid_names() {
    let err = rollout::tasks::resolve("tabletop_spatial,no_such_task").unwrap_err().to_string();
    assert!(
        err.contains("no_such_task") && err.contains("tabletop_goal") && err.contains("tabletop_40"),
        "{err}"
    );
    let tasks = rollout::tasks::resolve("tabletop_spatial, tabletop_goal/lift_blue_can").unwrap();
    assert_eq!(tasks.len(), 11);
    assert_eq!(rollout::tasks::resolve("tabletop_40").unwrap().len(), 40);
    let err =
        VecEnv::new(config(&["tabletop_goal/nope"], 1)).err().expect("an unknown task fails").to_string();
    assert!(err.contains("tabletop_goal/nope"), "{err}");
}

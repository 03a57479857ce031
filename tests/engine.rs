//! The rollout engine against the built-in suite: batched stepping, auto-reset, faults, bad input.

use std::time::{Duration, Instant};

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

/// An env that auto-resets into another task's episode (evaluations and curricula hand envs
/// from task to task) reports that task's instruction and step limit from then on: the policy
/// is told what the env now asks, not what its previous episode asked.
#[test]
fn an_auto_reset_into_another_task_reports_its_instruction_and_limit() {
    let mut env = VecEnv::new(config(&[LIFT, LIFT], 1)).unwrap();
    env.reset(&[spec(LIFT, 0), spec(LIFT, 0)]).unwrap();
    let mut place = VecEnv::new(config(&[PLACE], 1)).unwrap();
    place.reset(&[spec(PLACE, 0)]).unwrap();
    let (lift_text, lift_limit) = (env.instruction(0).to_string(), env.max_steps(0));
    assert_ne!(place.instruction(0), lift_text);
    assert_ne!(place.max_steps(0), lift_limit, "pick two tasks with different limits");
    let still = [[0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]; 2];
    for _ in 0..lift_limit {
        env.step(&still, &[spec(PLACE, 0), spec(LIFT, 1)]).unwrap();
    }
    assert_eq!(task_of(&env, 0), PLACE);
    assert_eq!(env.instruction(0), place.instruction(0), "env 0 now runs the place task");
    assert_eq!(env.max_steps(0), place.max_steps(0));
    assert_eq!(env.obs(0).image, place.obs(0).image);
    assert_eq!((env.instruction(1), env.max_steps(1)), (lift_text.as_str(), lift_limit), "env 1 still lifts");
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

/// The step timeout of the tests below: short, yet ample for a step of two small envs on a busy
/// 2-core machine.
const STEP_TIMEOUT: Duration = Duration::from_secs(2);
/// What a restart (a new worker process: Python, MuJoCo, its envs) may add on a busy machine.
const RESTART_ALLOWANCE: Duration = Duration::from_secs(20);

fn signal(pid: u32, sig: i32) {
    // SAFETY: plain syscall on a child process id.
    unsafe { libc::kill(pid as i32, sig) };
}

/// Resumes a stopped `pid` if the test is still running `after` from now, so a wait that is not
/// bounded fails the test's timing assertions instead of hanging it. Dropping the guard (at the
/// end of the test, or when it panics) calls it off.
fn watchdog(pid: u32, after: Duration) -> std::sync::mpsc::Sender<()> {
    let (guard, called_off) = std::sync::mpsc::channel::<()>();
    std::thread::spawn(move || {
        if called_off.recv_timeout(after) == Err(std::sync::mpsc::RecvTimeoutError::Timeout) {
            signal(pid, libc::SIGCONT);
        }
    });
    guard
}

/// Kills a worker while the engine is not waiting on it, and waits until it is dead: all its
/// threads gone and its pipes closed, yet not reaped (the engine's `Child` reaps it).
fn kill_idle(pid: u32) {
    signal(pid, libc::SIGKILL);
    // SAFETY: waitid on a child of this process; WNOWAIT leaves it to be reaped by its owner.
    let mut info: libc::siginfo_t = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::waitid(libc::P_PID, pid, &mut info, libc::WEXITED | libc::WNOWAIT) };
    assert_eq!(r, 0, "waiting for worker {pid}: {}", std::io::Error::last_os_error());
}

/// A worker stopped (SIGSTOP) between steps is a hang: the next step returns at the step
/// timeout with its episode a truncated fault, and the worker is replaced, counted and logged.
#[test]
fn a_worker_stopped_between_steps_times_out_and_is_restarted() {
    let mut config = config(&[LIFT, PLACE], 2);
    config.step_timeout = STEP_TIMEOUT;
    let mut env = VecEnv::new(config).unwrap();
    let specs = [spec(LIFT, 0), spec(PLACE, 0)];
    env.reset(&specs).unwrap();
    let still = [[0.0f32; 7]; 2];
    assert!(env.step(&still, &specs).unwrap().iter().all(|s| s.fault.is_none()));
    let victim = env.worker_pids()[1];
    signal(victim, libc::SIGSTOP);
    let _watchdog = watchdog(victim, Duration::from_secs(30));
    let started = Instant::now();
    let out = env.step(&still, &specs).unwrap();
    let took = started.elapsed();
    assert!(took >= STEP_TIMEOUT && took < STEP_TIMEOUT + RESTART_ALLOWANCE, "the step took {took:?}");
    assert!(out[0].fault.is_none() && out[0].episode_step == 2, "the other worker goes on: {:?}", out[0]);
    let reason = out[1].fault.as_deref().expect("the stopped worker's env reports a fault");
    assert!(reason.contains("worker 1 did not answer in time (stopped by a signal"), "{reason}");
    assert!(out[1].truncated && out[1].reset && !out[1].terminated, "{:?}", out[1]);
    assert_eq!((env.restarts(), env.stats().lost_episodes), (1, 1));
    let restart = env.recent_restarts()[0].clone();
    assert_eq!((restart.worker, restart.envs.clone(), restart.old_pid), (1, 1..2, victim));
    assert_eq!(restart.new_pid, env.worker_pids()[1]);
    assert!(restart.to_string().starts_with("worker 1 (envs 1..2) restarted (did not answer"), "{restart}");
    // The new worker runs env 1 from its next spec; env 0's episode goes on.
    let out = env.step(&still, &specs).unwrap();
    assert!(out.iter().all(|s| s.fault.is_none()), "{out:?}");
    assert_eq!((out[0].episode_step, out[1].episode_step), (3, 1));
}

/// A reset waits for a stopped worker at most the step timeout (not the 120 s start timeout),
/// then resets its envs in a new worker.
#[test]
fn a_reset_waits_for_a_stopped_worker_at_most_the_step_timeout() {
    let mut config = config(&[LIFT, LIFT], 2);
    config.step_timeout = STEP_TIMEOUT;
    let mut env = VecEnv::new(config).unwrap();
    env.reset(&[spec(LIFT, 3), spec(LIFT, 3)]).unwrap();
    let victim = env.worker_pids()[0];
    signal(victim, libc::SIGSTOP);
    let _watchdog = watchdog(victim, Duration::from_secs(30));
    let started = Instant::now();
    env.reset(&[spec(LIFT, 5), spec(LIFT, 5)]).unwrap();
    let took = started.elapsed();
    assert!(took >= STEP_TIMEOUT && took < STEP_TIMEOUT + RESTART_ALLOWANCE, "the reset took {took:?}");
    assert_eq!(env.obs(0).image, env.obs(1).image, "the new worker's env 0 starts init state 5 too");
    assert_eq!((env.restarts(), env.stats().lost_episodes), (1, 0));
    let restart = &env.recent_restarts()[0];
    assert!(restart.reason.contains("did not answer in time (stopped by a signal"), "{restart}");
    assert_eq!((restart.worker, restart.old_pid), (0, victim));
}

/// A worker killed while idle is found dead at the next step (or reset): restarted, logged and
/// counted, its episode a fault, the other worker untouched.
#[test]
fn a_worker_killed_while_idle_is_restarted_logged_and_counted() {
    let mut config = config(&[LIFT, PLACE], 2);
    config.step_timeout = STEP_TIMEOUT;
    let mut env = VecEnv::new(config).unwrap();
    let specs = [spec(LIFT, 1), spec(PLACE, 1)];
    env.reset(&specs).unwrap();
    let act = [[0.2f32, 0.0, -0.2, 0.0, 0.0, 0.0, 1.0]; 2];
    assert!(env.step(&act, &specs).unwrap().iter().all(|s| s.fault.is_none()));
    let victim = env.worker_pids()[0];
    kill_idle(victim);
    let out = env.step(&act, &specs).unwrap();
    let reason = out[0].fault.as_deref().expect("the killed worker's env reports a fault");
    assert!(
        reason.contains("worker 0 exited (signal: 9") && reason.contains("before its request was sent"),
        "{reason}"
    );
    assert!(out[0].truncated && out[0].reset, "{:?}", out[0]);
    assert!(out[1].fault.is_none() && out[1].episode_step == 2, "{:?}", out[1]);
    assert_eq!((env.restarts(), env.stats().lost_episodes), (1, 1));
    let restart = env.recent_restarts()[0].clone();
    assert!(
        restart.to_string().starts_with("worker 0 (envs 0..1) restarted (exited (signal: 9"),
        "{restart}"
    );
    assert_ne!(env.worker_pids()[0], victim);
    let out = env.step(&act, &specs).unwrap();
    assert!(out.iter().all(|s| s.fault.is_none()), "{out:?}");
    assert_eq!((out[0].episode_step, out[1].episode_step), (1, 3));

    // Killed while idle again, and found by a reset this time: the same.
    let victim = env.worker_pids()[0];
    kill_idle(victim);
    env.reset(&specs).unwrap();
    assert_eq!((env.restarts(), env.stats().lost_episodes), (2, 1));
    let restart = &env.recent_restarts()[1];
    assert!(restart.reason.contains("signal: 9") && restart.old_pid == victim, "{restart}");
    let out = env.step(&act, &specs).unwrap();
    assert!(out.iter().all(|s| s.fault.is_none() && s.episode_step == 1), "{out:?}");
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

/// `max_episode_steps` ends every episode at the cap, as truncated, and reports the capped limit;
/// a cap above the task's own limit changes nothing.
#[test]
fn a_step_cap_truncates_episodes_at_the_cap() {
    let mut c = config(&[LIFT], 1);
    c.max_episode_steps = 5;
    let mut env = VecEnv::new(c).unwrap();
    env.reset(&[spec(LIFT, 0)]).unwrap();
    assert_eq!(env.max_steps(0), 5);
    let still = [[0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]];
    for round in 0..2 {
        for step in 1..=5 {
            let out = env.step(&still, &[spec(LIFT, 1)]).unwrap();
            assert_eq!((out[0].episode_step, out[0].reset), (step, step == 5), "round {round}: {:?}", out[0]);
            assert_eq!(out[0].truncated, step == 5);
            assert!(!out[0].terminated && out[0].fault.is_none());
        }
    }
    let mut c = config(&[LIFT], 1);
    c.max_episode_steps = 100_000;
    let mut env = VecEnv::new(c).unwrap();
    env.reset(&[spec(LIFT, 0)]).unwrap();
    let own = VecEnv::new(config(&[LIFT], 1)).unwrap().max_steps(0);
    assert_eq!(env.max_steps(0), own);
}

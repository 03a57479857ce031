//! The worker process: hosts some environments in its own embedded Python (its own GIL), steps
//! them on request and writes their observations into shared memory.
//!
//! Started by the engine as a fresh process (never forked from one holding an EGL context,
//! libtorch's thread pools or an initialised Python, the usual cause of EGL deadlocks in Python
//! vector envs). Stdout carries the protocol; anything else printing to fd 1 (Python, MuJoCo) is
//! redirected to stderr first so it cannot corrupt the stream.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::os::fd::FromRawFd;

use anyhow::{anyhow, bail, Context, Result};
use pyo3::buffer::PyBuffer;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use crate::protocol::{
    read_message, write_message, LiberoProtocol, Request, ResetSpec, Response, SlotInfo, SlotLayout, SlotStep,
};
use crate::python;
use crate::shm::SharedObs;

/// Set in a worker's environment so that the binary that spawned it runs [`main`] instead.
pub const WORKER_ENV: &str = "VLA_RL_ENV_WORKER";

/// If this process was started as an environment worker, serves the engine and exits.
/// Call it first thing in `main` of every binary that creates a `VecEnv`.
pub fn run_if_worker() {
    if std::env::var_os(WORKER_ENV).is_some() {
        let code = match main() {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("env worker {}: {e:#}", std::process::id());
                1
            }
        };
        std::process::exit(code);
    }
}

/// The worker's loop: requests on stdin, responses on the original stdout.
pub fn main() -> Result<()> {
    // SAFETY: plain descriptor juggling before any other thread exists in this process. The
    // protocol's descriptor is close-on-exec: a process that Python or a library spawns must not
    // hold it open, or the engine would not see this worker's output close when it dies.
    let protocol_out = unsafe {
        let fd = libc::fcntl(1, libc::F_DUPFD_CLOEXEC, 3);
        if fd < 0 || libc::dup2(2, 1) < 0 {
            bail!("redirecting stdout: {}", std::io::Error::last_os_error());
        }
        File::from_raw_fd(fd)
    };
    let mut input = BufReader::new(std::io::stdin().lock());
    let mut output = BufWriter::new(protocol_out);
    python::init()?;
    let mut worker: Option<Worker> = None;
    while let Some(request) = read_message::<Request>(&mut input)? {
        let response = match request {
            Request::Init { shm_fd, total_slots, layout, slots, tasks, max_episode_steps } => {
                // SAFETY: the engine passes its observation memory's inherited descriptor.
                let shm = unsafe { SharedObs::from_inherited_fd(shm_fd, layout, total_slots)? };
                match Worker::create(shm, &slots, &tasks, max_episode_steps) {
                    Ok((w, infos)) => {
                        worker = Some(w);
                        Response::Ready { infos }
                    }
                    Err(e) => Response::Failed { message: format!("{e:#}") },
                }
            }
            Request::Probe { task, image_size, libero_protocol } => {
                match probe(&task, image_size, libero_protocol) {
                    Ok(proprio_dim) => Response::Probed { proprio_dim },
                    Err(e) => Response::Failed { message: format!("{e:#}") },
                }
            }
            Request::Reset { resets } => {
                match worker.as_mut().context("Reset before Init")?.reset_all(&resets) {
                    Ok(infos) => Response::Reset { infos },
                    Err(e) => Response::Failed { message: format!("{e:#}") },
                }
            }
            Request::Step { actions } => {
                Response::Step { steps: worker.as_mut().context("Step before Init")?.step_all(&actions) }
            }
            Request::Hang => loop {
                std::thread::park();
            },
            Request::Close => {
                write_message(&mut output, &Response::Closed)?;
                return Ok(());
            }
        };
        write_message(&mut output, &response)?;
    }
    Ok(())
}

struct Env {
    slot: usize,
    task: String,
    handle: Py<PyAny>,
    next: Option<ResetSpec>,
}

struct Worker {
    shm: SharedObs,
    envs: Vec<Env>,
    /// 0, or the step after which every episode ends as truncated (`VecEnvConfig`).
    max_episode_steps: u32,
}

impl Worker {
    fn create(
        shm: SharedObs,
        slots: &[usize],
        tasks: &[String],
        max_episode_steps: u32,
    ) -> Result<(Self, Vec<SlotInfo>)> {
        let layout = shm.layout();
        let mut worker = Worker { shm, envs: Vec::new(), max_episode_steps };
        let mut infos = Vec::new();
        for (&slot, task) in slots.iter().zip(tasks) {
            let (handle, mut info) = make_env(slot, task, layout)?;
            info.max_steps = worker.cap(info.max_steps);
            worker.envs.push(Env { slot, task: task.clone(), handle, next: None });
            infos.push(info);
        }
        Ok((worker, infos))
    }

    /// A task's step limit under the cap.
    fn cap(&self, task_max_steps: u32) -> u32 {
        crate::tasks::capped_max_steps(task_max_steps, self.max_episode_steps)
    }

    fn env_index(&self, slot: usize) -> Result<usize> {
        self.envs
            .iter()
            .position(|e| e.slot == slot)
            .ok_or_else(|| anyhow!("slot {slot} is not in this worker"))
    }

    fn reset_all(&mut self, resets: &[(usize, ResetSpec)]) -> Result<Vec<SlotInfo>> {
        let mut infos = Vec::new();
        for (slot, spec) in resets {
            let i = self.env_index(*slot)?;
            infos.push(self.reset_one(i, spec).with_context(|| format!("resetting env {slot} to {spec:?}"))?);
        }
        Ok(infos)
    }

    fn reset_one(&mut self, i: usize, spec: &ResetSpec) -> Result<SlotInfo> {
        let layout = self.shm.layout();
        let slot = self.envs[i].slot;
        if self.envs[i].task != spec.task {
            let (handle, _) = make_env(slot, &spec.task, layout)?;
            self.envs[i].handle = handle;
            self.envs[i].task = spec.task.clone();
        }
        Python::attach(|py| -> Result<SlotInfo> {
            let env = self.envs[i].handle.bind(py);
            let kwargs = PyDict::new(py);
            kwargs.set_item("init_state", spec.init_state)?;
            kwargs.set_item("seed", spec.seed)?;
            let obs = env.call_method("reset", (), Some(&kwargs)).map_err(|e| py_error(py, e))?;
            write_obs(&mut self.shm, slot, &obs)?;
            Ok(SlotInfo {
                slot,
                instruction: env.getattr("instruction")?.extract()?,
                max_steps: self.cap(env.getattr("max_steps")?.extract()?),
            })
        })
    }

    fn step_all(&mut self, actions: &[(usize, [f32; 7], ResetSpec)]) -> Vec<SlotStep> {
        let mut steps = Vec::with_capacity(actions.len());
        for (slot, action, next) in actions {
            let result = self.env_index(*slot).and_then(|i| {
                self.envs[i].next = Some(next.clone());
                self.step_one(i, action)
            });
            steps.push(result.unwrap_or_else(|e| SlotStep {
                slot: *slot,
                truncated: true,
                reset: false,
                error: Some(format!("{e:#}")),
                ..SlotStep::default()
            }));
        }
        steps
    }

    fn step_one(&mut self, i: usize, action: &[f32; 7]) -> Result<SlotStep> {
        let slot = self.envs[i].slot;
        let outcome = Python::attach(|py| -> Result<(f32, bool, bool, bool, u32)> {
            let env = self.envs[i].handle.bind(py);
            let np = py.import("numpy")?;
            let action = np.call_method1("array", (action.to_vec(), "float32"))?;
            let out = env.call_method1("step", (action,)).map_err(|e| py_error(py, e))?;
            let out = out.cast::<PyTuple>().map_err(|_| anyhow!("env.step did not return a tuple"))?;
            write_obs(&mut self.shm, slot, &out.get_item(0)?)?;
            let reward: f32 = out.get_item(1)?.extract()?;
            let terminated: bool = out.get_item(2)?.extract()?;
            let truncated: bool = out.get_item(3)?.extract()?;
            let info = out.get_item(4)?;
            let success: bool = info.get_item("success")?.extract()?;
            let step: u32 = info.get_item("step")?.extract()?;
            Ok((reward, terminated, truncated, success, step))
        });
        let (reward, terminated, truncated, success, episode_step) = match outcome {
            Ok(v) => v,
            // The episode cannot go on: end it as truncated and start the next one.
            Err(e) => {
                let error = Some(format!("{e:#}"));
                let next_info = Some(self.finish_episode(i)?);
                return Ok(SlotStep {
                    slot,
                    truncated: true,
                    reset: true,
                    error,
                    next_info,
                    ..SlotStep::default()
                });
            }
        };
        // The cap ends an episode the task would let go on, as its own limit does.
        let cap = self.max_episode_steps;
        let truncated = truncated || (!terminated && cap > 0 && episode_step >= cap);
        let done = terminated || truncated;
        let next_info = if done { Some(self.finish_episode(i)?) } else { None };
        Ok(SlotStep {
            slot,
            reward,
            terminated,
            truncated,
            success,
            episode_step,
            reset: done,
            error: None,
            next_info,
        })
    }

    /// Keeps the final observation and resets the env with its next spec (auto-reset); the
    /// next episode's facts, which the engine must learn (its task may differ).
    fn finish_episode(&mut self, i: usize) -> Result<SlotInfo> {
        self.shm.save_final(self.envs[i].slot);
        let next = self.envs[i].next.clone().context("no next episode given")?;
        self.reset_one(i, &next)
    }
}

fn make_env(slot: usize, task: &str, layout: SlotLayout) -> Result<(Py<PyAny>, SlotInfo)> {
    Python::attach(|py| {
        let envs = py.import("vla_rl_envs").map_err(|e| py_error(py, e))?;
        let kwargs = PyDict::new(py);
        kwargs.set_item("image_size", layout.image_size)?;
        kwargs.set_item("wrist_camera", layout.wrist_camera)?;
        kwargs.set_item("libero_protocol", layout.libero_protocol.as_str())?;
        let env = envs.call_method("make", (task,), Some(&kwargs)).map_err(|e| py_error(py, e))?;
        let info = SlotInfo {
            slot,
            instruction: env.getattr("instruction")?.extract()?,
            max_steps: env.getattr("max_steps")?.extract()?,
        };
        Ok((env.unbind(), info))
    })
}

/// Copies an observation dict into the slot: one memcpy per array, no per-pixel Python work.
fn write_obs(shm: &mut SharedObs, slot: usize, obs: &Bound<'_, PyAny>) -> Result<()> {
    let out = shm.obs_mut(slot, false);
    copy_array(&obs.get_item("image")?, out.image, "image")?;
    if !out.wrist.is_empty() {
        copy_array(&obs.get_item("wrist_image")?, out.wrist, "wrist_image")?;
    }
    copy_array(&obs.get_item("proprio")?, out.proprio, "proprio")?;
    Ok(())
}

fn copy_array(array: &Bound<'_, PyAny>, dst: &mut [u8], name: &str) -> Result<()> {
    if name == "proprio" {
        let buffer = PyBuffer::<f32>::get(array).map_err(|e| anyhow!("obs[{name:?}] is not float32: {e}"))?;
        copy_buffer(&buffer, dst, name)
    } else {
        let buffer = PyBuffer::<u8>::get(array).map_err(|e| anyhow!("obs[{name:?}] is not uint8: {e}"))?;
        copy_buffer(&buffer, dst, name)
    }
}

fn copy_buffer<T: pyo3::buffer::Element>(buffer: &PyBuffer<T>, dst: &mut [u8], name: &str) -> Result<()> {
    if !buffer.is_c_contiguous() {
        bail!("obs[{name:?}] is not C-contiguous");
    }
    if buffer.len_bytes() != dst.len() {
        bail!(
            "obs[{name:?}] has {} bytes (shape {:?}), the slot expects {}",
            buffer.len_bytes(),
            buffer.shape(),
            dst.len()
        );
    }
    // SAFETY: a contiguous buffer of `len_bytes`, kept alive by `buffer` while we copy it.
    let src = unsafe { std::slice::from_raw_parts(buffer.buf_ptr() as *const u8, buffer.len_bytes()) };
    dst.copy_from_slice(src);
    Ok(())
}

/// The proprio length of `task`'s observations.
fn probe(task: &str, image_size: u32, libero_protocol: LiberoProtocol) -> Result<usize> {
    let layout = SlotLayout { image_size, wrist_camera: false, proprio_len: 0, libero_protocol };
    let (env, _) = make_env(0, task, layout)?;
    Python::attach(|py| {
        let kwargs = PyDict::new(py);
        kwargs.set_item("init_state", 0)?;
        let obs = env.bind(py).call_method("reset", (), Some(&kwargs)).map_err(|e| py_error(py, e))?;
        let proprio = PyBuffer::<f32>::get(&obs.get_item("proprio")?)
            .map_err(|e| anyhow!("obs[\"proprio\"] is not float32: {e}"))?;
        Ok(proprio.item_count())
    })
}

/// A Python exception as text with its traceback's last line.
fn py_error(py: Python<'_>, e: PyErr) -> anyhow::Error {
    let tb = e.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    anyhow!("{e}\n{tb}")
}

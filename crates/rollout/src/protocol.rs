//! What the engine and a worker process say to each other.
//!
//! Control messages are length-prefixed JSON on the worker's stdin/stdout (small, a few hundred
//! bytes per env per step); observations never travel this way: the worker writes them straight
//! into the shared-memory slots of its environments (see [`crate::shm`]).

use std::io::{Read, Write};

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

/// How an environment starts its next episode.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResetSpec {
    /// Task name, e.g. `tabletop_spatial/pick_left_bowl_to_plate`.
    pub task: String,
    /// A fixed init state of the task (0..49), or `None` for a random one drawn from `seed`.
    pub init_state: Option<u32>,
    pub seed: u64,
}

/// How a real-LIBERO task's agent-view frame becomes the image in its slot, i.e. the image the
/// policy sees, in rollouts and evaluation alike (envs/README.md, "Evaluation protocol"). The
/// built-in tasks ignore it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LiberoProtocol {
    /// OpenVLA's `run_libero_eval.py`: rendered at 256, turned 180°, JPEG round trip (quality
    /// 95), lanczos3 to `image_size` (224 is OpenVLA's).
    #[default]
    Openvla,
    /// The same, then OpenVLA's center crop of 0.9 of the area resized back (`center_crop=True`,
    /// for checkpoints fine-tuned with image augmentation).
    OpenvlaCenterCrop,
    /// Rendered at `image_size` and turned 180° only.
    Native,
}

impl LiberoProtocol {
    /// The name `vla_rl_envs.make(..., libero_protocol=...)` takes (`libero.PROTOCOLS`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Openvla => "openvla",
            Self::OpenvlaCenterCrop => "openvla_center_crop",
            Self::Native => "native",
        }
    }

    /// Whether evaluation runs OpenVLA's episodes (the benchmark's init states, in order).
    pub fn is_openvla(self) -> bool {
        !matches!(self, Self::Native)
    }
}

/// Engine -> worker.
#[derive(Debug, Serialize, Deserialize)]
pub enum Request {
    /// Create one environment of `task` and report its observation sizes.
    Probe {
        task: String,
        image_size: u32,
        libero_protocol: LiberoProtocol,
    },
    /// Create the worker's environments: one per slot, each with the task of its first episode.
    Init {
        shm_fd: i32,
        total_slots: usize,
        layout: SlotLayout,
        slots: Vec<usize>,
        tasks: Vec<String>,
        /// Episodes end as truncated after this many steps if the task's own limit is longer
        /// (0: the task's own).
        max_episode_steps: u32,
    },
    /// Reset each listed slot.
    Reset {
        resets: Vec<(usize, ResetSpec)>,
    },
    /// Step every slot of the worker; a finished episode is reset at once with its `next` spec.
    Step {
        actions: Vec<(usize, [f32; 7], ResetSpec)>,
    },
    /// Test hook: stop answering (to exercise the engine's timeout).
    Hang,
    Close,
}

/// Per-slot result of a step.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct SlotStep {
    pub slot: usize,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub success: bool,
    /// Steps taken in the episode that this step belongs to (1 for its first step).
    pub episode_step: u32,
    /// Set when the episode ended at this step: the final observation is in the slot's
    /// `final` region and the live region already holds the first observation of the next one.
    pub reset: bool,
    /// Why the episode ended abnormally (a Python exception), if it did.
    pub error: Option<String>,
    /// With `reset`: the next episode's instruction and step limit (it may be another task's).
    pub next_info: Option<SlotInfo>,
}

/// Facts about one environment once created.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SlotInfo {
    pub slot: usize,
    pub instruction: String,
    pub max_steps: u32,
}

/// Worker -> engine.
#[derive(Debug, Serialize, Deserialize)]
pub enum Response {
    Probed {
        proprio_dim: usize,
    },
    Ready {
        infos: Vec<SlotInfo>,
    },
    Reset {
        infos: Vec<SlotInfo>,
    },
    Step {
        steps: Vec<SlotStep>,
    },
    /// The request failed as a whole (e.g. an environment could not be created).
    Failed {
        message: String,
    },
    Closed,
}

/// Byte layout of one environment's slot in shared memory (identical for all slots).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlotLayout {
    /// Images are square: `image_size` x `image_size` x 3 bytes.
    pub image_size: u32,
    pub wrist_camera: bool,
    pub proprio_len: usize,
    /// What a LIBERO task's image holds (the bytes are the same size either way).
    pub libero_protocol: LiberoProtocol,
}

impl SlotLayout {
    pub fn image_len(&self) -> usize {
        3 * (self.image_size as usize).pow(2)
    }
    /// Each part of an observation starts on a 64-byte boundary.
    fn padded(bytes: usize) -> usize {
        bytes.div_ceil(64) * 64
    }
    /// Offsets of (image, wrist image, proprio) within one observation.
    pub fn offsets(&self) -> (usize, usize, usize) {
        let image = Self::padded(self.image_len());
        let wrist = if self.wrist_camera { image } else { 0 };
        (0, image, image + wrist)
    }
    pub fn obs_bytes(&self) -> usize {
        let (_, _, proprio) = self.offsets();
        proprio + Self::padded(4 * self.proprio_len)
    }
    /// A slot holds the live observation followed by the final observation of the last episode.
    pub fn slot_bytes(&self) -> usize {
        2 * self.obs_bytes()
    }
}

/// Largest message accepted: a bound so a corrupted stream fails cleanly instead of allocating.
const MAX_MESSAGE: usize = 64 << 20;

/// One message as it goes on the wire: its length (u32, little-endian), then its JSON.
pub fn encode_message<T: Serialize>(message: &T) -> Result<Vec<u8>> {
    let json = serde_json::to_vec(message)?;
    ensure!(
        json.len() <= MAX_MESSAGE,
        "message of {} bytes exceeds the {MAX_MESSAGE}-byte limit",
        json.len()
    );
    let mut bytes = Vec::with_capacity(4 + json.len());
    bytes.extend_from_slice(&(json.len() as u32).to_le_bytes());
    bytes.extend_from_slice(&json);
    Ok(bytes)
}

pub fn write_message<T: Serialize>(out: &mut impl Write, message: &T) -> Result<()> {
    out.write_all(&encode_message(message)?)?;
    out.flush()?;
    Ok(())
}

/// Reads one message; `Ok(None)` at a clean end of stream.
pub fn read_message<T: for<'de> Deserialize<'de>>(input: &mut impl Read) -> Result<Option<T>> {
    let mut len = [0u8; 4];
    match input.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e.into()),
    }
    let len = u32::from_le_bytes(len) as usize;
    if len > MAX_MESSAGE {
        bail!("message of {len} bytes exceeds the {MAX_MESSAGE}-byte limit: the stream is corrupt");
    }
    let mut bytes = vec![0u8; len];
    input.read_exact(&mut bytes).context("message cut short")?;
    Ok(Some(serde_json::from_slice(&bytes).context("undecodable message")?))
}

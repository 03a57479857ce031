//! The one reader of recorded demonstrations, format `vla_rl_envs.demos.v1` (written by
//! `vla_rl_envs.record`; envs/README.md, "Demonstrations"): `index.json` plus one safetensors
//! file per episode.
//!
//! Everything comes back as plain Rust data (no tch), checked on the way in: dtypes, shapes
//! against the episode length, the index entry against the file's own metadata, and no NaN/Inf
//! in any float tensor. `images` and `actions` are required (behaviour cloning needs nothing
//! else); the other tensors are optional here, so an older recording without `executed_actions`
//! still loads for SFT, and the consumers that need them (RPRM labels: `proprio`,
//! `gripper_events`) say so with the file's name.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

/// The `format` field of `index.json`.
pub const FORMAT: &str = "vla_rl_envs.demos.v1";

/// Action width: `[dx, dy, dz, droll, dpitch, dyaw, gripper]`.
pub const ACTION_DIM: usize = 7;

/// One line of `index.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IndexEntry {
    /// The episode file, relative to the demo folder.
    pub path: String,
    pub task: String,
    /// Number of actions (T).
    pub length: usize,
    pub success: bool,
}

/// `index.json` of a demo folder.
#[derive(Clone, Debug)]
pub struct DemoIndex {
    /// The demo folder (episode paths are relative to it).
    pub dir: PathBuf,
    pub episodes: Vec<IndexEntry>,
}

#[derive(Deserialize)]
struct IndexFile {
    format: String,
    episodes: Vec<IndexEntry>,
}

impl DemoIndex {
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("index.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let file: IndexFile =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        ensure!(
            file.format == FORMAT,
            "{}: unknown format {:?} (this reader knows {FORMAT:?})",
            path.display(),
            file.format
        );
        Ok(Self { dir: dir.to_path_buf(), episodes: file.episodes })
    }

    /// Loads episode `i` of the index.
    pub fn episode(&self, i: usize) -> Result<DemoEpisode> {
        DemoEpisode::load(&self.dir, &self.episodes[i])
    }
}

/// The string metadata (`__metadata__`) of an episode file. `task`, `instruction` and `success`
/// are required; the rest is as recorded, `None` when the file lacks the key.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeMetadata {
    pub task: String,
    pub instruction: String,
    pub success: bool,
    pub suite: Option<String>,
    /// `"0"`..`"49"` (a fixed init state) or `"random"`.
    pub init_state: Option<String>,
    /// The random init state's seed (empty for fixed states).
    pub seed: Option<String>,
    pub image_size: Option<u32>,
    pub noise_std: Option<f64>,
}

/// One recorded episode, T steps. Step t is the observation action t was taken from.
#[derive(Clone, Debug)]
pub struct DemoEpisode {
    /// The episode file (demo folder joined with the index entry's path).
    pub path: PathBuf,
    pub metadata: EpisodeMetadata,
    /// uint8, `image_shape` = [T, H, W, 3], row-major.
    pub images: Vec<u8>,
    pub image_shape: [usize; 4],
    /// The expert's noise-free action at each step (the label), in [-1, 1].
    pub actions: Vec<[f32; ACTION_DIM]>,
    /// The action actually stepped (`actions` + noise on the motion dims, clipped).
    pub executed_actions: Option<Vec<[f32; ACTION_DIM]>>,
    /// [T][D]: `[ee_x, ee_y, ee_z, roll, pitch, yaw, finger_left, finger_right]` for the built-in
    /// suite and LIBERO (envs/README.md, "Observations").
    pub proprio: Option<Vec<Vec<f32>>>,
    /// Steps t where the commanded gripper flipped by action t, strictly increasing, in 0..T.
    pub gripper_events: Option<Vec<i64>>,
    /// Reward after action t.
    pub rewards: Option<Vec<f32>>,
    /// The scene's object and fixture positions at each observation (the vision stage's
    /// targets; recordings from before it lack them).
    pub scene_state: Option<SceneState>,
}

/// `scene_state` [T, S] with its column names (metadata `scene_state_names`), e.g.
/// `red_cube.x`, `plate.y`.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneState {
    pub names: Vec<String>,
    /// [T][S].
    pub rows: Vec<Vec<f32>>,
}

impl DemoEpisode {
    /// Reads `dir/entry.path` and checks it against the index entry.
    pub fn load(dir: &Path, entry: &IndexEntry) -> Result<Self> {
        let path = dir.join(&entry.path);
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let episode = Self::from_bytes(&path, &bytes)?;
        let m = &episode.metadata;
        let p = path.display();
        ensure!(m.task == entry.task, "{p}: task {:?}, but index.json says {:?}", m.task, entry.task);
        ensure!(
            m.success == entry.success,
            "{p}: success {}, but index.json says {}",
            m.success,
            entry.success
        );
        ensure!(
            episode.len() == entry.length,
            "{p}: {} steps, but index.json says length {}",
            episode.len(),
            entry.length
        );
        Ok(episode)
    }

    /// Parses an episode file's bytes; `path` only names it in errors.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let p = path.display();
        let (_, header) =
            SafeTensors::read_metadata(bytes).with_context(|| format!("{p}: not a safetensors file"))?;
        let file = SafeTensors::deserialize(bytes).with_context(|| format!("{p}: corrupt safetensors"))?;
        let metadata = parse_metadata(path, header.metadata().as_ref())?;

        let images =
            tensor(&file, path, "images", Dtype::U8)?.with_context(|| format!("{p}: no tensor `images`"))?;
        let shape = images.shape();
        ensure!(
            shape.len() == 4 && shape[3] == 3 && shape[0] > 0,
            "{p}: `images` has shape {shape:?}, expected [T, H, W, 3] with T ≥ 1"
        );
        let image_shape = [shape[0], shape[1], shape[2], shape[3]];
        let steps = shape[0];

        let actions = tensor(&file, path, "actions", Dtype::F32)?
            .with_context(|| format!("{p}: no tensor `actions`"))?;
        let actions = rows7(path, "actions", &actions, steps)?;
        let executed_actions = match tensor(&file, path, "executed_actions", Dtype::F32)? {
            Some(v) => Some(rows7(path, "executed_actions", &v, steps)?),
            None => None,
        };
        let proprio = match tensor(&file, path, "proprio", Dtype::F32)? {
            Some(v) => {
                let s = v.shape();
                ensure!(
                    s.len() == 2 && s[0] == steps && s[1] > 0,
                    "{p}: `proprio` has shape {s:?}, expected [{steps}, D] (one row per image)"
                );
                let flat = finite_f32(path, "proprio", &v)?;
                Some(flat.chunks_exact(s[1]).map(<[f32]>::to_vec).collect())
            }
            None => None,
        };
        let gripper_events = match tensor(&file, path, "gripper_events", Dtype::I64)? {
            Some(v) => {
                ensure!(
                    v.shape().len() == 1,
                    "{p}: `gripper_events` has shape {:?}, expected [K]",
                    v.shape()
                );
                let events: Vec<i64> = v
                    .data()
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
                    .collect();
                let in_range = events.iter().all(|&e| (0..steps as i64).contains(&e));
                let increasing = events.windows(2).all(|w| w[0] < w[1]);
                ensure!(
                    in_range && increasing,
                    "{p}: `gripper_events` {events:?} must be strictly increasing steps in 0..{steps}"
                );
                Some(events)
            }
            None => None,
        };
        let rewards = match tensor(&file, path, "rewards", Dtype::F32)? {
            Some(v) => {
                ensure!(v.shape() == [steps], "{p}: `rewards` has shape {:?}, expected [{steps}]", v.shape());
                Some(finite_f32(path, "rewards", &v)?)
            }
            None => None,
        };
        let scene_state = match tensor(&file, path, "scene_state", Dtype::F32)? {
            Some(v) => {
                let names: Vec<String> = header
                    .metadata()
                    .as_ref()
                    .and_then(|m| m.get("scene_state_names"))
                    .with_context(|| format!("{p}: `scene_state` without metadata `scene_state_names`"))?
                    .split(',')
                    .map(str::to_string)
                    .collect();
                let s = v.shape();
                ensure!(
                    s.len() == 2 && s[0] == steps && s[1] == names.len(),
                    "{p}: `scene_state` has shape {s:?}, expected [{steps}, {}] (one row per image, one \
                     column per name of `scene_state_names`)",
                    names.len()
                );
                let flat = finite_f32(path, "scene_state", &v)?;
                Some(SceneState { names, rows: flat.chunks_exact(s[1]).map(<[f32]>::to_vec).collect() })
            }
            None => None,
        };
        Ok(Self {
            path: path.to_path_buf(),
            metadata,
            scene_state,
            images: images.data().to_vec(),
            image_shape,
            actions,
            executed_actions,
            proprio,
            gripper_events,
            rewards,
        })
    }

    /// T, the number of steps (actions).
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

fn parse_metadata(path: &Path, meta: Option<&HashMap<String, String>>) -> Result<EpisodeMetadata> {
    let p = path.display();
    let empty = HashMap::new();
    let meta = meta.unwrap_or(&empty);
    let required = |key: &str| -> Result<String> {
        meta.get(key).cloned().with_context(|| format!("{p}: no `{key}` in the metadata"))
    };
    let success = match required("success")?.as_str() {
        "true" => true,
        "false" => false,
        other => bail!("{p}: metadata `success` is {other:?}, expected \"true\" or \"false\""),
    };
    let image_size = match meta.get("image_size") {
        Some(s) => Some(s.parse().with_context(|| format!("{p}: metadata `image_size` = {s:?}"))?),
        None => None,
    };
    let noise_std = match meta.get("noise_std") {
        Some(s) => Some(s.parse().with_context(|| format!("{p}: metadata `noise_std` = {s:?}"))?),
        None => None,
    };
    Ok(EpisodeMetadata {
        task: required("task")?,
        instruction: required("instruction")?,
        success,
        suite: meta.get("suite").cloned(),
        init_state: meta.get("init_state").cloned(),
        seed: meta.get("seed").cloned(),
        image_size,
        noise_std,
    })
}

/// The tensor `name` if the file has it, with its dtype checked.
fn tensor<'a>(
    file: &SafeTensors<'a>,
    path: &Path,
    name: &str,
    dtype: Dtype,
) -> Result<Option<TensorView<'a>>> {
    let view = match file.tensor(name) {
        Ok(v) => v,
        Err(safetensors::SafeTensorError::TensorNotFound(_)) => return Ok(None),
        Err(e) => bail!("{}: tensor `{name}`: {e}", path.display()),
    };
    ensure!(view.dtype() == dtype, "{}: `{name}` is {:?}, expected {dtype:?}", path.display(), view.dtype());
    Ok(Some(view))
}

/// A float32 tensor's values (little-endian, as safetensors stores them), all finite.
fn finite_f32(path: &Path, name: &str, view: &TensorView<'_>) -> Result<Vec<f32>> {
    let values: Vec<f32> =
        view.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
    if let Some(i) = values.iter().position(|x| !x.is_finite()) {
        let row = view.shape().iter().skip(1).product::<usize>().max(1);
        bail!(
            "{}: `{name}` holds {} at step {}, entry {} (NaN/Inf are not valid demonstration data)",
            path.display(),
            values[i],
            i / row,
            i % row
        );
    }
    Ok(values)
}

fn rows7(path: &Path, name: &str, view: &TensorView<'_>, steps: usize) -> Result<Vec<[f32; ACTION_DIM]>> {
    ensure!(
        view.shape() == [steps, ACTION_DIM],
        "{}: `{name}` has shape {:?}, expected [{steps}, {ACTION_DIM}] (one row per image)",
        path.display(),
        view.shape()
    );
    let flat = finite_f32(path, name, view)?;
    Ok(flat.chunks_exact(ACTION_DIM).map(|r| r.try_into().expect("7 floats")).collect())
}

/// One episode for `write_episode`: flat row-major arrays, T steps.
pub struct EpisodeData<'a> {
    /// uint8 [T, hw, hw, 3].
    pub images: &'a [u8],
    pub image_hw: usize,
    /// f32 [T, 7]: what was executed (a policy's actions are their own labels).
    pub actions: &'a [f32],
    /// f32 [T, proprio_len].
    pub proprio: &'a [f32],
    pub proprio_len: usize,
    pub rewards: &'a [f32],
    /// The string metadata (`task`, `instruction`, `success`, ...; envs/README.md).
    pub metadata: HashMap<String, String>,
}

/// Writes one episode file of this format (`vla_rl_envs.record` writes the experts'; this writes
/// a policy's, e.g. `vla-rl eval --save-episodes`), with `gripper_events` computed as the
/// environment counts them.
pub fn write_episode(path: &Path, e: &EpisodeData<'_>) -> Result<()> {
    let steps = e.rewards.len();
    ensure!(
        e.actions.len() == steps * ACTION_DIM
            && e.images.len() == steps * e.image_hw * e.image_hw * 3
            && e.proprio.len() == steps * e.proprio_len,
        "{}: inconsistent episode arrays for {steps} steps",
        path.display()
    );
    let f32_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let (actions, proprio, rewards) = (f32_bytes(e.actions), f32_bytes(e.proprio), f32_bytes(e.rewards));
    let events = gripper_events(e.actions);
    let events: Vec<u8> = events.iter().flat_map(|x| x.to_le_bytes()).collect();
    let hw = e.image_hw;
    let views = [
        ("images", TensorView::new(Dtype::U8, vec![steps, hw, hw, 3], e.images)?),
        ("actions", TensorView::new(Dtype::F32, vec![steps, ACTION_DIM], &actions)?),
        ("executed_actions", TensorView::new(Dtype::F32, vec![steps, ACTION_DIM], &actions)?),
        ("proprio", TensorView::new(Dtype::F32, vec![steps, e.proprio_len], &proprio)?),
        ("gripper_events", TensorView::new(Dtype::I64, vec![events.len() / 8], &events)?),
        ("rewards", TensorView::new(Dtype::F32, vec![steps], &rewards)?),
    ];
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    safetensors::serialize_to_file(views, Some(e.metadata.clone()), path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Writes `dir/index.json` for `entries`.
pub fn write_index(dir: &Path, entries: &[IndexEntry]) -> Result<()> {
    let path = dir.join("index.json");
    let json = serde_json::json!({"format": FORMAT, "episodes": entries});
    std::fs::write(&path, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", path.display()))
}

/// Steps t where the commanded gripper flips, as the environment counts them (envs/env.py):
/// the gripper starts open, a positive command closes it, zero leaves it as it is.
pub fn gripper_events(actions: &[f32]) -> Vec<i64> {
    let mut closed = false;
    let mut events = Vec::new();
    for (t, a) in actions.chunks(ACTION_DIM).enumerate() {
        if a[6] != 0.0 {
            let c = a[6] > 0.0;
            if c != closed {
                events.push(t as i64);
            }
            closed = c;
        }
    }
    events
}

/// Writes demo folders in the recorder's format, for tests here and in other crates
/// (`vla_rl_envs.record` is the real writer).
pub mod fixture {
    use super::*;

    /// One episode's content; `None` tensors are left out of the file.
    #[derive(Clone, Debug)]
    pub struct Episode {
        pub task: String,
        pub instruction: String,
        pub success: bool,
        pub image_hw: usize,
        pub actions: Vec<[f32; ACTION_DIM]>,
        pub proprio: Option<Vec<[f32; 8]>>,
        pub gripper_events: Option<Vec<i64>>,
        pub with_rewards: bool,
        pub scene_state: Option<SceneState>,
    }

    impl Episode {
        /// `steps` steps of zero motion with the gripper open, proprio at the origin.
        pub fn still(task: &str, steps: usize, success: bool) -> Self {
            Self {
                task: task.into(),
                instruction: format!("do {task}"),
                success,
                image_hw: 4,
                actions: vec![[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]; steps],
                proprio: Some(vec![[0.0; 8]; steps]),
                gripper_events: Some(vec![]),
                with_rewards: true,
                scene_state: None,
            }
        }
    }

    fn le_bytes_f32(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
        values.into_iter().flat_map(f32::to_le_bytes).collect()
    }

    /// Writes `episodes` as `dir/<task>/<i:04d>.safetensors` and `dir/index.json`.
    pub fn write(dir: &Path, episodes: &[Episode]) -> Result<()> {
        let mut index = Vec::new();
        for (i, ep) in episodes.iter().enumerate() {
            let steps = ep.actions.len();
            let rel = format!("{}/{i:04}.safetensors", ep.task);
            // Image pixel values encode (step, position) so a test can tell steps apart.
            let px = ep.image_hw * ep.image_hw * 3;
            let images: Vec<u8> = (0..steps * px).map(|k| ((k / px) * 7 + (k % px) % 5) as u8).collect();
            let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![
                ("images".into(), Dtype::U8, vec![steps, ep.image_hw, ep.image_hw, 3], images),
                (
                    "actions".into(),
                    Dtype::F32,
                    vec![steps, ACTION_DIM],
                    le_bytes_f32(ep.actions.iter().flatten().copied()),
                ),
            ];
            if let Some(proprio) = &ep.proprio {
                let flat = le_bytes_f32(proprio.iter().flatten().copied());
                tensors.push(("proprio".into(), Dtype::F32, vec![proprio.len(), 8], flat));
            }
            if let Some(events) = &ep.gripper_events {
                let flat: Vec<u8> = events.iter().flat_map(|e| e.to_le_bytes()).collect();
                tensors.push(("gripper_events".into(), Dtype::I64, vec![events.len()], flat));
            }
            if ep.with_rewards {
                let r = (0..steps).map(|t| if ep.success && t + 1 == steps { 1.0 } else { 0.0 });
                tensors.push(("rewards".into(), Dtype::F32, vec![steps], le_bytes_f32(r)));
            }
            if let Some(scene) = &ep.scene_state {
                let flat = le_bytes_f32(scene.rows.iter().flatten().copied());
                let width = scene.rows.first().map_or(0, Vec::len); // may differ from the names (tests)
                tensors.push(("scene_state".into(), Dtype::F32, vec![scene.rows.len(), width], flat));
            }
            let views: Vec<(String, TensorView<'_>)> = tensors
                .iter()
                .map(|(n, d, s, b)| Ok((n.clone(), TensorView::new(*d, s.clone(), b)?)))
                .collect::<Result<_>>()?;
            let mut meta: HashMap<String, String> = [
                ("task", ep.task.clone()),
                ("instruction", ep.instruction.clone()),
                ("success", ep.success.to_string()),
                ("suite", ep.task.split('/').next().unwrap_or("").to_string()),
                ("init_state", "random".to_string()),
                ("seed", i.to_string()),
                ("image_size", ep.image_hw.to_string()),
                ("noise_std", "0.0".to_string()),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
            if let Some(scene) = &ep.scene_state {
                meta.insert("scene_state_names".into(), scene.names.join(","));
            }
            let bytes = safetensors::serialize(views, Some(meta))?;
            let file = dir.join(&rel);
            std::fs::create_dir_all(file.parent().expect("has a parent"))?;
            std::fs::write(&file, bytes).with_context(|| format!("writing {}", file.display()))?;
            index.push(IndexEntry { path: rel, task: ep.task.clone(), length: steps, success: ep.success });
        }
        let json = serde_json::json!({"format": FORMAT, "episodes": index});
        std::fs::write(dir.join("index.json"), serde_json::to_string_pretty(&json)?)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::fixture::{write, Episode};
    use super::*;

    #[test]
    fn gripper_events_count_flips_from_open() {
        let mut actions = vec![0.0f32; 7 * 6];
        for (t, g) in [-1.0, 0.5, 0.0, 1.0, -0.2, -1.0].iter().enumerate() {
            actions[t * 7 + 6] = *g;
        }
        // open (no event), close at 1, hold at 2, still closed at 3, open at 4.
        assert_eq!(gripper_events(&actions), vec![1, 4]);
    }

    /// What `write_episode` writes, the reader reads back as it was given.
    #[test]
    fn a_written_policy_episode_reads_back() {
        let dir = std::env::temp_dir().join(format!("vla-rl-write-episode-{}", std::process::id()));
        let steps = 3;
        let images: Vec<u8> = (0..steps * 2 * 2 * 3).map(|k| k as u8).collect();
        let mut actions = vec![0.1f32; steps * 7];
        for t in 0..steps {
            actions[t * 7 + 6] = if t == 1 { 1.0 } else { -1.0 };
        }
        let proprio: Vec<f32> = (0..steps * 8).map(|k| k as f32 * 0.01).collect();
        let rewards = vec![0.0, 0.0, 1.0];
        let metadata: HashMap<String, String> =
            [("task", "s/t"), ("instruction", "do it"), ("success", "true")]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect();
        let data = EpisodeData {
            images: &images,
            image_hw: 2,
            actions: &actions,
            proprio: &proprio,
            proprio_len: 8,
            rewards: &rewards,
            metadata,
        };
        write_episode(&dir.join("s/t/0000.safetensors"), &data).unwrap();
        let entry = IndexEntry {
            path: "s/t/0000.safetensors".into(),
            task: "s/t".into(),
            length: steps,
            success: true,
        };
        write_index(&dir, std::slice::from_ref(&entry)).unwrap();
        let index = DemoIndex::load(&dir).unwrap();
        let back = index.episode(0).unwrap();
        assert_eq!(back.images, images);
        assert_eq!(back.actions.iter().flatten().copied().collect::<Vec<f32>>(), actions);
        assert_eq!(back.gripper_events.as_deref(), Some(&[1i64, 2][..]));
        assert!(back.metadata.success);
        std::fs::remove_dir_all(dir).unwrap();
    }

    fn scripted(task: &str, success: bool) -> Episode {
        let mut ep = Episode::still(task, 5, success);
        for (t, a) in ep.actions.iter_mut().enumerate() {
            a[0] = 0.1 * t as f32;
            a[6] = if t >= 2 { 1.0 } else { -1.0 };
        }
        ep.proprio = Some((0..5).map(|t| [0.01 * t as f32, 0.0, 0.1, 0.0, 0.0, 0.0, 0.045, 0.045]).collect());
        ep.gripper_events = Some(vec![2]);
        ep
    }

    fn err_of(r: Result<DemoEpisode>) -> String {
        format!("{:#}", r.expect_err("should fail"))
    }

    #[test]
    fn an_episode_reads_back_as_written() {
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), &[scripted("suite/a", true), scripted("suite/b", false)]).unwrap();
        let index = DemoIndex::load(dir.path()).unwrap();
        assert_eq!(index.episodes.len(), 2);
        assert_eq!(index.episodes[1].path, "suite/b/0001.safetensors");
        let ep = index.episode(0).unwrap();
        assert_eq!(ep.len(), 5);
        assert_eq!(ep.image_shape, [5, 4, 4, 3]);
        assert_eq!(ep.images.len(), 5 * 4 * 4 * 3);
        assert_eq!(ep.images[4 * 4 * 3], 7, "the first pixel of step 1");
        assert_eq!(ep.actions[3], [0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(ep.proprio.as_ref().unwrap()[4][0], 0.04);
        assert_eq!(ep.proprio.as_ref().unwrap()[4].len(), 8);
        assert_eq!(ep.gripper_events.as_deref(), Some(&[2][..]));
        assert_eq!(ep.rewards.as_deref(), Some(&[0.0, 0.0, 0.0, 0.0, 1.0][..]));
        assert_eq!(ep.executed_actions, None);
        assert_eq!(ep.metadata.task, "suite/a");
        assert_eq!(ep.metadata.instruction, "do suite/a");
        assert!(ep.metadata.success);
        assert_eq!((ep.metadata.image_size, ep.metadata.noise_std), (Some(4), Some(0.0)));
        assert!(!index.episode(1).unwrap().metadata.success);
    }

    #[test]
    fn optional_tensors_may_be_missing() {
        let dir = tempfile::tempdir().unwrap();
        let mut ep = scripted("suite/a", true);
        ep.proprio = None;
        ep.gripper_events = None;
        ep.with_rewards = false;
        write(dir.path(), &[ep]).unwrap();
        let ep = DemoIndex::load(dir.path()).unwrap().episode(0).unwrap();
        assert_eq!((ep.proprio, ep.gripper_events, ep.rewards), (None, None, None));
    }

    #[test]
    fn scene_state_reads_back_with_its_names_and_a_bad_width_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let names: Vec<String> = ["cube.x", "cube.y", "cube.z"].map(String::from).to_vec();
        let mut good = scripted("suite/a", true);
        let rows: Vec<Vec<f32>> = (0..5).map(|t| vec![0.1 * t as f32, -0.2, 0.02]).collect();
        good.scene_state = Some(SceneState { names: names.clone(), rows: rows.clone() });
        let mut bad = scripted("suite/b", true);
        bad.scene_state = Some(SceneState { names: names[..2].to_vec(), rows });
        write(dir.path(), &[good, bad]).unwrap();
        let index = DemoIndex::load(dir.path()).unwrap();
        let scene = index.episode(0).unwrap().scene_state.unwrap();
        assert_eq!(scene.names, names);
        assert_eq!((scene.rows.len(), scene.rows[3][0], scene.rows[4][1]), (5, 0.3, -0.2));
        let err = err_of(index.episode(1));
        assert!(
            err.contains("suite/b/0001.safetensors") && err.contains("`scene_state` has shape [5, 3]"),
            "{err}"
        );
        assert!(err.contains("expected [5, 2]"), "{err}");
    }

    #[test]
    fn nan_in_actions_or_proprio_names_the_file_and_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let mut bad_action = scripted("suite/a", true);
        bad_action.actions[3][1] = f32::NAN;
        let mut bad_proprio = scripted("suite/b", true);
        bad_proprio.proprio.as_mut().unwrap()[2][7] = f32::INFINITY;
        write(dir.path(), &[bad_action, bad_proprio]).unwrap();
        let index = DemoIndex::load(dir.path()).unwrap();
        let err = err_of(index.episode(0));
        assert!(err.contains("suite/a/0000.safetensors") && err.contains("`actions`"), "{err}");
        assert!(err.contains("NaN") && err.contains("step 3, entry 1"), "{err}");
        let err = err_of(index.episode(1));
        assert!(err.contains("suite/b/0001.safetensors") && err.contains("`proprio`"), "{err}");
        assert!(err.contains("inf") && err.contains("step 2, entry 7"), "{err}");
    }

    #[test]
    fn shape_and_index_mismatches_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut short_proprio = scripted("suite/a", true);
        short_proprio.proprio.as_mut().unwrap().pop();
        let mut late_event = scripted("suite/b", true);
        late_event.gripper_events = Some(vec![2, 9]);
        write(dir.path(), &[short_proprio, late_event, scripted("suite/c", true)]).unwrap();
        let mut index = DemoIndex::load(dir.path()).unwrap();
        let err = err_of(index.episode(0));
        assert!(err.contains("0000.safetensors") && err.contains("`proprio` has shape [4, 8]"), "{err}");
        let err = err_of(index.episode(1));
        assert!(err.contains("0001.safetensors") && err.contains("[2, 9]"), "{err}");
        index.episodes[2].length = 6;
        let err = err_of(index.episode(2));
        assert!(err.contains("5 steps") && err.contains("length 6"), "{err}");
        index.episodes[2].length = 5;
        index.episodes[2].success = false;
        let err = err_of(index.episode(2));
        assert!(err.contains("success true") && err.contains("index.json"), "{err}");
    }

    #[test]
    fn a_wrong_format_or_a_missing_file_is_named() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("index.json"), r#"{"format": "other.v9", "episodes": []}"#).unwrap();
        let err = format!("{:#}", DemoIndex::load(dir.path()).unwrap_err());
        assert!(err.contains("index.json") && err.contains("other.v9"), "{err}");
        let err = format!("{:#}", DemoIndex::load(&dir.path().join("nowhere")).unwrap_err());
        assert!(err.contains("nowhere/index.json"), "{err}");
        let entry = IndexEntry { path: "x.safetensors".into(), task: "t".into(), length: 1, success: true };
        let err = err_of(DemoEpisode::load(dir.path(), &entry));
        assert!(err.contains("x.safetensors"), "{err}");
        std::fs::write(dir.path().join("x.safetensors"), b"not safetensors").unwrap();
        let err = err_of(DemoEpisode::load(dir.path(), &entry));
        assert!(err.contains("x.safetensors: not a safetensors file"), "{err}");
    }

    #[test]
    fn wrong_dtypes_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let bytes: Vec<u8> = vec![0; 4 * 7 * 2];
        let views = vec![
            ("images".to_string(), TensorView::new(Dtype::U8, vec![1, 1, 1, 3], &bytes[..3]).unwrap()),
            ("actions".to_string(), TensorView::new(Dtype::F64, vec![1, 7], &bytes[..56]).unwrap()),
        ];
        let meta: HashMap<String, String> = [("task", "t"), ("instruction", "i"), ("success", "true")]
            .map(|(k, v)| (k.into(), v.into()))
            .into();
        std::fs::write(dir.path().join("e.safetensors"), safetensors::serialize(views, Some(meta)).unwrap())
            .unwrap();
        let entry = IndexEntry { path: "e.safetensors".into(), task: "t".into(), length: 1, success: true };
        let err = err_of(DemoEpisode::load(dir.path(), &entry));
        assert!(err.contains("e.safetensors: `actions` is F64, expected F32"), "{err}");
    }
}

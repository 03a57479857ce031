//! Demonstrations (format `vla_rl_envs.demos.v1`, envs/README.md) as SFT samples: one per step,
//! the observed image, the instruction and the 7 action tokens of the expert's action.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, ensure, Result};
use openvla::config::ActionStats;
use openvla::ActionTokenizer;
use rollout::demos::{DemoEpisode, DemoIndex};
use tch::{Kind, Tensor};

/// All steps of the successful episodes of a demo folder.
pub struct DemoSet {
    /// uint8 [N, H, W, 3].
    pub images: Tensor,
    /// f32 [N, 7], in the environment's action units.
    pub actions: Tensor,
    /// Instruction of each sample, as an index into `instructions`.
    pub instruction_ids: Vec<usize>,
    pub instructions: Vec<String>,
    pub episodes: usize,
    /// [start, end) sample rows of each sample's episode (HyperVLA reads the first frame, and
    /// action chunks the following actions).
    pub episode_rows: Vec<(usize, usize)>,
    /// The vision stage's targets, or why there are none (the first episode file without
    /// `proprio` or `scene_state`).
    pub scene: std::result::Result<SceneTargets, String>,
}

/// A demonstration set as an SFT checkpoint's fingerprint names it (`DemoSet::identity`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DemoIdentity {
    /// Samples (steps of successful episodes).
    pub frames: usize,
    /// 16 hex digits; empty in checkpoints written before it was recorded (then not compared).
    #[serde(default)]
    pub checksum: String,
}

/// What the vision stage regresses from each image: the proprio's columns (`ee.x` ... `finger_right`)
/// and the scene's (`red_cube.x`, `plate.y`, ...; the union over the folder's tasks).
pub struct SceneTargets {
    pub names: Vec<String>,
    /// f32 [N, S]; NaN where the sample's task has no such object.
    pub values: Tensor,
}

/// What the goal-position loss (`sft.goal_position_coef`) regresses from each sample: the
/// position of the first scene entity its instruction names (`goal0`, the object to move: x, y,
/// z) and of the second (`goal1`, the destination: x, y), e.g. the red cube's and the plate's
/// for "put the red cube on the plate".
pub struct GoalTargets {
    /// `goal0.x` ... `goal1.y`.
    pub names: Vec<String>,
    /// f32 [N, 5]; NaN where the instruction names no second entity (or it has no such column).
    pub values: Tensor,
}

/// Target columns standardised over their present entries, as the vision stage and the
/// goal-position loss regress them.
pub struct StandardisedTargets {
    /// (value - column mean) / column std, 0 where the entry is missing.
    pub values: Tensor,
    /// f32: 1 where the entry is present, 0 where it is missing.
    pub weight: Tensor,
    /// f32 [C]: each column's std, at least `min_std` (multiply back for metres).
    pub std: Tensor,
}

impl StandardisedTargets {
    /// `values`: f32 [N, C], NaN where missing. A column varying less than `min_std` (a
    /// top-down gripper's roll) is centred but not blown up into noise.
    pub fn new(values: &Tensor, min_std: f64) -> Self {
        let weight = values.isfinite().to_kind(Kind::Float);
        let values = values.nan_to_num(0.0, None, None);
        let count = weight.sum_dim_intlist(0, false, Kind::Float).clamp_min(1.0);
        let mean = (&values * &weight).sum_dim_intlist(0, false, Kind::Float) / &count;
        let var = ((&values - &mean).square() * &weight).sum_dim_intlist(0, false, Kind::Float) / &count;
        let std = var.sqrt().clamp_min(min_std);
        Self { values: (&values - &mean) / &std * &weight, weight, std }
    }
}

/// Column names of the built-in suite's and LIBERO's 8-wide proprio (envs/README.md).
pub const PROPRIO_NAMES: [&str; 8] =
    ["ee.x", "ee.y", "ee.z", "ee.roll", "ee.pitch", "ee.yaw", "finger_left", "finger_right"];

/// Gathers each episode's named columns into one [N, S] table over the union of the names.
#[derive(Default)]
struct SceneColumns {
    names: Vec<String>,
    /// Per sample: (column index, value).
    rows: Vec<Vec<(usize, f32)>>,
    missing: Option<String>,
}

impl SceneColumns {
    fn add(&mut self, episode: &DemoEpisode) {
        if self.missing.is_some() {
            return;
        }
        let (Some(proprio), Some(scene)) = (&episode.proprio, &episode.scene_state) else {
            self.missing = Some(format!(
                "{} has no `{}` (recorded before the vision stage's targets: record the demos again)",
                episode.path.display(),
                if episode.proprio.is_none() { "proprio" } else { "scene_state" }
            ));
            return;
        };
        let width = proprio.first().map_or(0, Vec::len);
        let proprio_names: Vec<String> = if width == PROPRIO_NAMES.len() {
            PROPRIO_NAMES.iter().map(|n| n.to_string()).collect()
        } else {
            (0..width).map(|k| format!("proprio.{k}")).collect()
        };
        let columns: Vec<usize> =
            proprio_names.iter().chain(&scene.names).map(|name| self.column(name)).collect();
        for (p, s) in proprio.iter().zip(&scene.rows) {
            self.rows.push(columns.iter().copied().zip(p.iter().chain(s).copied()).collect());
        }
    }

    fn column(&mut self, name: &str) -> usize {
        self.names.iter().position(|n| n == name).unwrap_or_else(|| {
            self.names.push(name.to_string());
            self.names.len() - 1
        })
    }

    fn finish(self) -> std::result::Result<SceneTargets, String> {
        if let Some(missing) = self.missing {
            return Err(missing);
        }
        let s = self.names.len();
        let mut values = vec![f32::NAN; self.rows.len() * s];
        for (i, row) in self.rows.iter().enumerate() {
            for &(c, v) in row {
                values[i * s + c] = v;
            }
        }
        let n = self.rows.len() as i64;
        Ok(SceneTargets { names: self.names, values: Tensor::from_slice(&values).view([n, s as i64]) })
    }
}

impl DemoSet {
    /// Reads the folder with `rollout::demos` (which checks shapes, dtypes and finiteness).
    pub fn load(dir: &Path) -> Result<Self> {
        let index = DemoIndex::load(dir)?;
        let (mut images, mut actions, mut instruction_ids) = (Vec::new(), Vec::new(), Vec::new());
        let mut episode_rows = Vec::new();
        let mut instructions: Vec<String> = Vec::new();
        let mut first_shape: Option<(String, [usize; 4])> = None;
        let mut scene = SceneColumns::default();
        for entry in index.episodes.iter().filter(|e| e.success) {
            let episode = DemoEpisode::load(dir, entry)?;
            let [steps, h, w, c] = episode.image_shape;
            // One batch tensor needs one image size; say which file breaks it.
            match &first_shape {
                None => first_shape = Some((episode.path.display().to_string(), episode.image_shape)),
                Some((first, [_, h0, w0, _])) => ensure!(
                    (h, w) == (*h0, *w0),
                    "{}: images are {h}x{w}, but {first} has {h0}x{w0}",
                    episode.path.display()
                ),
            }
            scene.add(&episode);
            let instruction = episode.metadata.instruction;
            let id = match instructions.iter().position(|i| *i == instruction) {
                Some(id) => id,
                None => {
                    instructions.push(instruction);
                    instructions.len() - 1
                }
            };
            let start = instruction_ids.len();
            episode_rows.extend(std::iter::repeat_n((start, start + steps), steps));
            instruction_ids.extend(std::iter::repeat_n(id, steps));
            images.push(Tensor::from_slice(&episode.images).view([
                steps as i64,
                h as i64,
                w as i64,
                c as i64,
            ]));
            let flat: Vec<f32> = episode.actions.iter().flatten().copied().collect();
            actions.push(Tensor::from_slice(&flat).view([steps as i64, 7]));
        }
        let episodes = images.len();
        if episodes == 0 {
            bail!("{}: no successful episodes", dir.display());
        }
        Ok(Self {
            images: Tensor::cat(&images, 0),
            actions: Tensor::cat(&actions, 0),
            instruction_ids,
            instructions,
            episodes,
            episode_rows,
            scene: scene.finish(),
        })
    }

    pub fn len(&self) -> usize {
        self.instruction_ids.len()
    }

    /// What an SFT checkpoint remembers of its demonstrations: their frame count and a checksum
    /// of their images, actions and instructions (two folders of as many frames, e.g. recorded
    /// with another expert or noise, differ in it).
    pub fn identity(&self) -> DemoIdentity {
        let mut h = dist::checksum::hash_tensor(0, "images", &self.images);
        h = dist::checksum::hash_tensor(h, "actions", &self.actions);
        let ids: Vec<i64> = self.instruction_ids.iter().map(|&i| i as i64).collect();
        h = dist::checksum::hash_tensor(h, "instruction_ids", &Tensor::from_slice(&ids));
        for (k, text) in self.instructions.iter().enumerate() {
            h = dist::checksum::hash_tensor(h, text, &Tensor::from_slice(&[k as i64]));
        }
        DemoIdentity { frames: self.len(), checksum: format!("{h:016x}") }
    }

    pub fn is_empty(&self) -> bool {
        self.instruction_ids.is_empty()
    }

    /// The goal-position targets (`GoalTargets`), from the scene state's columns and the
    /// entities each instruction names; an instruction that names none is an error naming it.
    pub fn goal_targets(&self) -> Result<GoalTargets> {
        let scene = self.scene.as_ref().map_err(|why| anyhow::anyhow!("{why}"))?;
        let column = |name: &str| scene.names.iter().position(|n| n == name);
        let mut entities: Vec<&str> = Vec::new();
        for name in &scene.names {
            if let Some((entity, _)) = name.rsplit_once('.') {
                if !PROPRIO_NAMES.contains(&name.as_str())
                    && entity != "proprio"
                    && !entities.contains(&entity)
                {
                    entities.push(entity);
                }
            }
        }
        let axes: [(usize, &str); 5] = [(0, "x"), (0, "y"), (0, "z"), (1, "x"), (1, "y")];
        // Per instruction, the scene columns of its five targets (None: no such entity or axis).
        let mut columns: Vec<[Option<usize>; 5]> = Vec::new();
        for instruction in &self.instructions {
            let named = named_entities(instruction, &entities);
            ensure!(
                !named.is_empty(),
                "sft.goal_position_coef > 0: the instruction {instruction:?} names none of the scene's \
                 objects and fixtures ({})",
                entities.join(", ")
            );
            columns.push(axes.map(|(k, axis)| named.get(k).and_then(|e| column(&format!("{e}.{axis}")))));
        }
        let values = Vec::<f32>::try_from(scene.values.flatten(0, -1))?;
        let width = scene.names.len();
        let rows: Vec<f32> = (0..self.len())
            .flat_map(|i| {
                columns[self.instruction_ids[i]].map(|c| c.map_or(f32::NAN, |c| values[i * width + c]))
            })
            .collect();
        Ok(GoalTargets {
            names: axes.iter().map(|(k, axis)| format!("goal{k}.{axis}")).collect(),
            values: Tensor::from_slice(&rows).view([self.len() as i64, 5]),
        })
    }

    /// OpenVLA's normalisation statistics of the actions (`action_stats`).
    pub fn action_stats(&self) -> ActionStats {
        action_stats(&self.actions)
    }

    /// The 7 action tokens of every sample, [N, 7] int64.
    pub fn action_tokens(&self, stats: &ActionStats, tokenizer: &ActionTokenizer) -> Result<Tensor> {
        let actions = Vec::<f32>::try_from(self.actions.flatten(0, -1))?;
        let tokens: Vec<i64> = actions
            .chunks(7)
            .flat_map(|a| {
                let a: Vec<f64> = a.iter().map(|&x| f64::from(x)).collect();
                tokenizer.encode(&normalize(&a, stats))
            })
            .collect();
        Ok(Tensor::from_slice(&tokens).view([-1, 7]))
    }
}

/// The entities (scene names such as `red_cube`, read as "red cube") that `instruction` names,
/// in the order it names them; a name inside a longer one that is also named ("block" in
/// "green block") does not count on its own.
pub fn named_entities<'a>(instruction: &str, entities: &[&'a str]) -> Vec<&'a str> {
    let text = instruction.to_lowercase();
    let is_word = |c: char| c.is_alphanumeric();
    let mut found: Vec<(usize, usize, &str)> = Vec::new();
    for &entity in entities {
        let phrase = entity.replace('_', " ").to_lowercase();
        let hit = text.match_indices(&phrase).find(|&(at, _)| {
            let before = text[..at].chars().next_back().is_none_or(|c| !is_word(c));
            let after = text[at + phrase.len()..].chars().next().is_none_or(|c| !is_word(c));
            before && after
        });
        if let Some((at, _)) = hit {
            found.push((at, at + phrase.len(), entity));
        }
    }
    let inside = |a: &(usize, usize, &str), b: &(usize, usize, &str)| {
        a != b && b.0 <= a.0 && a.1 <= b.1 && (b.1 - b.0) > (a.1 - a.0)
    };
    let mut named: Vec<(usize, usize, &str)> =
        found.iter().filter(|a| !found.iter().any(|b| inside(a, b))).copied().collect();
    named.sort();
    named.into_iter().map(|(_, _, e)| e).collect()
}

/// q01/q99 of each action dimension of `actions` [N, 7] (OpenVLA's normalisation statistics:
/// numpy's linear quantiles, as its `get_dataset_statistics`); the gripper (last dimension) is
/// not normalised. Also `mean`, `std`, `min` and `max`, as OpenVLA's statistics files carry them.
pub fn action_stats(actions: &Tensor) -> ActionStats {
    let list = |t: Tensor| -> serde_json::Value {
        Vec::<f64>::try_from(t.to_kind(Kind::Double)).expect("7 floats").into()
    };
    let quantile = |q: f64| -> Vec<f64> {
        let qs = actions.quantile_scalar(q, 0, false, "linear");
        Vec::<f64>::try_from(qs.to_kind(Kind::Double)).expect("7 floats")
    };
    let double = actions.to_kind(Kind::Double);
    let extra = BTreeMap::from([
        ("mean".to_string(), list(double.mean_dim(0, false, Kind::Double))),
        ("std".to_string(), list(double.std_dim(0, false, false))),
        ("min".to_string(), list(double.amin(0, false))),
        ("max".to_string(), list(double.amax(0, false))),
    ]);
    ActionStats {
        q01: quantile(0.01),
        q99: quantile(0.99),
        mask: Some(vec![true, true, true, true, true, true, false]),
        extra,
    }
}

/// The action statistics of a demo folder's successful episodes (what SFT on it trains with),
/// reading their actions only, and their counts: (statistics, transitions, episodes).
pub fn folder_action_stats(dir: &Path) -> Result<(ActionStats, usize, usize)> {
    let index = DemoIndex::load(dir)?;
    let mut rows: Vec<f32> = Vec::new();
    let mut episodes = 0;
    for entry in index.episodes.iter().filter(|e| e.success) {
        let episode = DemoEpisode::load(dir, entry)?;
        rows.extend(episode.actions.iter().flatten());
        episodes += 1;
    }
    ensure!(episodes > 0, "{}: no successful episodes", dir.display());
    let n = rows.len() / 7;
    Ok((action_stats(&Tensor::from_slice(&rows).view([n as i64, 7])), n, episodes))
}

/// Inverse of `openvla::unnormalize`: OpenVLA's `2 (a - q01) / (q99 - q01 + 1e-8) - 1`, clipped
/// to [-1, 1], on the dimensions the mask selects.
pub fn normalize(action: &[f64], stats: &ActionStats) -> Vec<f64> {
    action
        .iter()
        .enumerate()
        .map(|(i, &a)| {
            let on = stats.mask.as_ref().is_none_or(|m| m[i]);
            if on {
                (2.0 * (a - stats.q01[i]) / (stats.q99[i] - stats.q01[i] + 1e-8) - 1.0).clamp(-1.0, 1.0)
            } else {
                a
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rollout::demos::fixture::{write, Episode};

    /// Present entries come out with mean 0 and std 1 per column, missing ones as 0 with weight
    /// 0 (they do not move the column's mean), and a constant column stays 0, not noise.
    #[test]
    fn targets_are_standardised_over_their_present_entries() {
        let nan = f32::NAN;
        #[rustfmt::skip]
        let values = Tensor::from_slice(&[
            1.0f32, 0.5, nan,
            3.0,    0.5, 2.0,
            nan,    0.5, 4.0,
            5.0,    0.5, nan,
        ]).view([4, 3]);
        let t = StandardisedTargets::new(&values, 0.01);
        let got = |r: i64, c: i64| t.values.double_value(&[r, c]);
        let std0 = (8.0f64 / 3.0).sqrt(); // column 0: 1, 3, 5 (mean 3)
        for (r, want) in [(0, -2.0 / std0), (1, 0.0), (2, 0.0), (3, 2.0 / std0)] {
            assert!((got(r, 0) - want).abs() < 1e-6, "row {r}: {} vs {want}", got(r, 0));
        }
        assert!((t.std.double_value(&[0]) - std0).abs() < 1e-6);
        assert_eq!((0..4).map(|r| got(r, 1)).collect::<Vec<_>>(), [0.0; 4], "a constant column");
        assert_eq!(t.std.double_value(&[1]), 0.01_f32 as f64);
        assert_eq!((got(1, 2), got(2, 2)), (-1.0, 1.0), "column 2: 2, 4 (mean 3, std 1)");
        let weight: Vec<f32> = Vec::try_from(t.weight.flatten(0, 1)).unwrap();
        assert_eq!(weight, [1., 1., 0., 1., 1., 1., 0., 1., 1., 1., 1., 0.]);
    }

    #[test]
    fn loads_the_successful_episodes_only() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = Episode::still("s/a", 3, true);
        a.actions[1][0] = 0.5;
        let b = Episode::still("s/b", 4, false);
        let c = Episode::still("s/c", 2, true);
        write(dir.path(), &[a, b, c]).unwrap();
        let set = DemoSet::load(dir.path()).unwrap();
        assert_eq!((set.episodes, set.len()), (2, 5));
        assert_eq!(set.images.size(), [5, 4, 4, 3]);
        assert_eq!(set.actions.size(), [5, 7]);
        assert_eq!(set.actions.double_value(&[1, 0]), 0.5);
        assert_eq!(set.images.int64_value(&[1, 0, 0, 0]), 7, "step 1 of the first episode");
        assert_eq!(set.instruction_ids, [0, 0, 0, 1, 1]);
        assert_eq!(set.episode_rows, [(0, 3), (0, 3), (0, 3), (3, 5), (3, 5)]);
        assert_eq!(set.instructions, ["do s/a", "do s/c"]);
    }

    /// The identity an SFT checkpoint keeps: equal for the same folder read twice, different for
    /// as many frames with one action, one image or one instruction changed.
    #[test]
    fn the_identity_changes_with_any_frame_of_the_demos() {
        let load = |edit: &dyn Fn(&mut Episode)| {
            let dir = tempfile::tempdir().unwrap();
            let mut a = Episode::still("s/a", 3, true);
            edit(&mut a);
            write(dir.path(), &[a, Episode::still("s/c", 2, true)]).unwrap();
            DemoSet::load(dir.path()).unwrap()
        };
        let base = load(&|_| {}).identity();
        assert_eq!((base.frames, base.checksum.len()), (5, 16));
        assert_eq!(load(&|_| {}).identity(), base);
        let shifted = load(&|_| {});
        let _ = shifted.images.get(4).fill_(9);
        let others = [
            load(&|e| e.actions[2][3] = 0.25).identity(),
            load(&|e| e.instruction = "do something else".into()).identity(),
            shifted.identity(),
        ];
        for other in others {
            assert_eq!(other.frames, 5);
            assert_ne!(other.checksum, base.checksum);
        }
    }

    #[test]
    fn mixed_image_sizes_and_no_successes_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut big = Episode::still("s/b", 2, true);
        big.image_hw = 8;
        write(dir.path(), &[Episode::still("s/a", 2, true), big]).unwrap();
        let err = format!("{:#}", DemoSet::load(dir.path()).err().unwrap());
        assert!(err.contains("s/b/0001.safetensors: images are 8x8") && err.contains("4x4"), "{err}");
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), &[Episode::still("s/a", 2, false)]).unwrap();
        let err = format!("{:#}", DemoSet::load(dir.path()).err().unwrap());
        assert!(err.contains("no successful episodes"), "{err}");
    }

    /// The vision stage's targets: proprio columns, then the scene columns by name over the
    /// tasks (an object only one task has is NaN in the other's rows); one file without
    /// `scene_state` leaves none, naming it.
    #[test]
    fn scene_targets_join_columns_by_name_or_name_the_file_without() {
        use rollout::demos::SceneState;
        let scene = |names: &[&str], steps: usize, v: f32| SceneState {
            names: names.iter().map(|n| n.to_string()).collect(),
            rows: vec![vec![v; names.len()]; steps],
        };
        let dir = tempfile::tempdir().unwrap();
        let mut a = Episode::still("s/a", 2, true);
        a.scene_state = Some(scene(&["cube.x", "plate.x"], 2, 0.5));
        let mut b = Episode::still("s/b", 3, true);
        b.scene_state = Some(scene(&["can.x", "cube.x"], 3, -0.25));
        let failed = Episode::still("s/c", 1, false); // failures are not samples: not needed
        write(dir.path(), &[a, b.clone(), failed]).unwrap();
        let set = DemoSet::load(dir.path()).unwrap();
        let targets = set.scene.as_ref().unwrap();
        assert_eq!(&targets.names[..8], PROPRIO_NAMES);
        assert_eq!(&targets.names[8..], ["cube.x", "plate.x", "can.x"]);
        assert_eq!(targets.values.size(), [5, 11]);
        let row = |i: i64| Vec::<f32>::try_from(targets.values.get(i).narrow(0, 8, 3)).unwrap();
        assert_eq!(row(0)[..2], [0.5, 0.5]);
        assert!(row(0)[2].is_nan() && row(2)[1].is_nan(), "{:?} {:?}", row(0), row(2));
        assert_eq!((row(2)[0], row(2)[2]), (-0.25, -0.25));

        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), &[b, Episode::still("s/old", 2, true)]).unwrap();
        let why = DemoSet::load(dir.path()).unwrap().scene.err().unwrap();
        assert!(why.contains("s/old/0001.safetensors has no `scene_state`"), "{why}");
    }

    #[test]
    fn an_instruction_names_its_entities_in_order_and_whole_words_only() {
        let entities = ["plate", "red_cube", "green_block", "block", "basket"];
        let named = |i: &str| named_entities(i, &entities);
        assert_eq!(named("put the red cube on the plate"), ["red_cube", "plate"]);
        assert_eq!(named("stack the red cube on the green block"), ["red_cube", "green_block"]);
        assert_eq!(named("Pick up the green block and lift it"), ["green_block"]);
        assert_eq!(named("put the block in the basket"), ["block", "basket"]);
        assert_eq!(named("move the plates"), Vec::<&str>::new(), "not inside another word");
    }

    /// The goal targets: the first named entity's x, y, z, the second's x, y; NaN where a
    /// task names one; an instruction naming nothing is refused by name.
    #[test]
    fn goal_targets_follow_the_instruction_and_name_one_that_names_nothing() {
        use rollout::demos::SceneState;
        let names: Vec<String> =
            ["red_cube.x", "red_cube.y", "red_cube.z", "plate.x", "plate.y"].map(String::from).to_vec();
        let dir = tempfile::tempdir().unwrap();
        let mut put = Episode::still("s/put", 2, true);
        put.instruction = "put the red cube on the plate".into();
        put.scene_state =
            Some(SceneState { names: names.clone(), rows: vec![vec![1.0, 2.0, 3.0, 4.0, 5.0]; 2] });
        let mut lift = Episode::still("s/lift", 1, true);
        lift.instruction = "lift the red cube".into();
        lift.scene_state =
            Some(SceneState { names: names.clone(), rows: vec![vec![6.0, 7.0, 8.0, 9.0, 10.0]] });
        write(dir.path(), &[put, lift]).unwrap();
        let set = DemoSet::load(dir.path()).unwrap();
        let goal = set.goal_targets().unwrap();
        assert_eq!(goal.names, ["goal0.x", "goal0.y", "goal0.z", "goal1.x", "goal1.y"]);
        let row = |i: i64| Vec::<f32>::try_from(goal.values.get(i)).unwrap();
        assert_eq!(row(1), [1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(row(2)[..3], [6.0, 7.0, 8.0]);
        assert!(row(2)[3].is_nan() && row(2)[4].is_nan(), "the lift names no destination: {:?}", row(2));

        let dir = tempfile::tempdir().unwrap();
        let mut odd = Episode::still("s/odd", 1, true);
        odd.instruction = "wave".into();
        odd.scene_state = Some(SceneState { names, rows: vec![vec![0.0; 5]] });
        write(dir.path(), &[odd]).unwrap();
        let err = format!("{:#}", DemoSet::load(dir.path()).unwrap().goal_targets().err().unwrap());
        assert!(err.contains("\"wave\" names none") && err.contains("red_cube, plate"), "{err}");
    }

    #[test]
    fn normalize_inverts_unnormalize_inside_the_range() {
        let stats = ActionStats {
            q01: vec![-0.5, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0],
            q99: vec![0.5, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            mask: Some(vec![true, true, true, true, true, true, false]),
            extra: BTreeMap::new(),
        };
        let a = [0.25, 1.5, -0.3, 0.0, 0.0, 0.0, -1.0];
        let back = openvla::unnormalize(&normalize(&a, &stats), &stats).unwrap();
        for (x, y) in a.iter().zip(&back) {
            assert!((x - y).abs() < 1e-6, "{a:?} -> {back:?}");
        }
    }
}

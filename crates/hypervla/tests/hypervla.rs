//! The hypernetwork's properties the design relies on, on the tiny config with random weights.

use hypervla::model::Checkpoint;
use hypervla::{ActionDistribution, HyperVlaConfig};
use openvla::layers::WeightInit;
use tch::{Device, Kind, Tensor};

fn model(config: &HyperVlaConfig, seed: i64) -> Checkpoint {
    tch::manual_seed(seed);
    Checkpoint::build(config, Device::Cpu, WeightInit::Random).unwrap()
}

fn frames(b: i64, seed: i64) -> Tensor {
    tch::manual_seed(seed);
    Tensor::randint(256, [b, 64, 64, 3], (Kind::Uint8, Device::Cpu))
}

/// Moves the heads' weights off their zero init, as training would.
fn train_a_little(ckpt: &Checkpoint) {
    tch::no_grad(|| {
        for (name, mut v) in ckpt.vs.variables() {
            if name.starts_with("hypernet.heads.") && name.ends_with(".weight") {
                let _ = v.g_add_(&(v.randn_like() * 0.02));
            }
        }
    });
}

fn generate(ckpt: &mut Checkpoint, instructions: &[&str], images: &Tensor) -> Vec<Tensor> {
    let text = ckpt.tokenizer.batch(instructions, Device::Cpu).unwrap();
    let pixels = ckpt.model.pixel_values(images).unwrap();
    let (class, _) = ckpt.model.encode_frames(&pixels).unwrap();
    ckpt.model.generate(&ckpt.model.context(&text, &class))
}

fn max_diff_between_rows(weights: &[Tensor], a: i64, b: i64) -> f64 {
    weights.iter().map(|w| (w.get(a) - w.get(b)).abs().max().double_value(&[])).fold(0.0, f64::max)
}

#[test]
fn the_released_design_generates_201500_parameters() {
    let config = HyperVlaConfig::builtin("hypervla-paper").unwrap();
    let specs = hypervla::base::specs(&config);
    let generated: i64 = specs.iter().map(|s| s.numel()).sum();
    assert_eq!(generated, 201_500);
    // One Linear(128 -> numel) head per tensor: ~26.0M, as the reference reports.
    let heads = generated * (config.context.width + 1);
    assert!((25_900_000..26_100_000).contains(&heads), "{heads}");
}

#[test]
fn bias_hyper_init_gives_every_context_the_same_ordinary_policy_at_step_zero() {
    let config = HyperVlaConfig::builtin("hypervla-tiny").unwrap();
    let mut ckpt = model(&config, 1);
    let w = generate(&mut ckpt, &["pick up the blue can", "open the top drawer"], &frames(2, 2));
    assert_eq!(max_diff_between_rows(&w, 0, 1), 0.0);
    // The generated LayerNorm scales start at 1 and linear weights at LeCun std 1/sqrt(fan_in).
    let scale = &w[ckpt.model.specs.iter().position(|s| s.name == "layers.0.norm1.weight").unwrap()];
    assert!((scale.mean(Kind::Float).double_value(&[]) - 1.0).abs() < 1e-6);
    let k = ckpt.model.specs.iter().position(|s| s.name == "layers.0.mlp.fc1.weight").unwrap();
    let std = w[k].std(true).double_value(&[]);
    assert!((std - 1.0 / 8.0).abs() < 0.01, "fc1 std {std}, want 1/sqrt(64)");
    // Without it (hyperfan-style random heads), contexts differ from the start.
    let mut other = model(&HyperVlaConfig { bias_hyper_init: false, ..config }, 1);
    let w = generate(&mut other, &["pick up the blue can", "open the top drawer"], &frames(2, 2));
    assert!(max_diff_between_rows(&w, 0, 1) > 1e-3);
}

#[test]
fn generated_weights_change_with_the_instruction_and_not_otherwise() {
    let config = HyperVlaConfig::builtin("hypervla-tiny").unwrap();
    let mut ckpt = model(&config, 3);
    train_a_little(&ckpt);
    let same = frames(1, 4).repeat([3, 1, 1, 1]);
    let w =
        generate(&mut ckpt, &["pick up the blue can", "pick up the blue can", "open the top drawer"], &same);
    assert_eq!(max_diff_between_rows(&w, 0, 1), 0.0, "identical contexts, identical policies");
    assert!(max_diff_between_rows(&w, 0, 2) > 1e-4, "another instruction, another policy");
    // Alone or in a batch with others, an instruction gets the same policy (padding is masked).
    let alone = generate(&mut ckpt, &["open the top drawer"], &same.narrow(0, 0, 1));
    let d = alone
        .iter()
        .zip(&w)
        .map(|(a, b)| (a.get(0) - b.get(2)).abs().max().double_value(&[]))
        .fold(0.0, f64::max);
    assert!(d < 1e-5, "batching changed the policy by {d}");
    // The first image is part of the context too.
    let w2 = generate(&mut ckpt, &["pick up the blue can"; 2], &frames(2, 5));
    assert!(max_diff_between_rows(&w2, 0, 1) > 1e-5);
}

#[test]
fn context_normalisation_sets_the_scale_of_e() {
    let config = HyperVlaConfig::builtin("hypervla-tiny").unwrap();
    let d = config.context.width as f64;
    for (on, want) in [(true, 1.0), (false, d.sqrt())] {
        let mut ckpt = model(&HyperVlaConfig { context_norm: on, ..config.clone() }, 6);
        let text = ckpt
            .tokenizer
            .batch(&["pick up the blue can", "put the bowl on the plate"], Device::Cpu)
            .unwrap();
        let pixels = ckpt.model.pixel_values(&frames(2, 7)).unwrap();
        let (class, _) = ckpt.model.encode_frames(&pixels).unwrap();
        let e = ckpt.model.context(&text, &class);
        let norms: Vec<f64> =
            Vec::try_from(e.norm_scalaropt_dim(2, [1], false).to_kind(Kind::Double)).unwrap();
        for n in norms {
            assert!((n - want).abs() < 0.01 * want, "context_norm {on}: |e| = {n}, want {want}");
        }
    }
}

#[test]
fn gradients_of_the_action_log_prob_reach_the_hypernetwork_heads() {
    let config = HyperVlaConfig::builtin("hypervla-tiny").unwrap();
    let mut ckpt = model(&config, 8);
    train_a_little(&ckpt);
    let images = frames(3, 9);
    let text = ckpt.tokenizer.batch(&["pick up the blue can"; 3], Device::Cpu).unwrap();
    let pixels = ckpt.model.pixel_values(&images).unwrap();
    let (class, patches) = ckpt.model.encode_frames(&pixels).unwrap();
    let weights = ckpt.model.generate(&ckpt.model.context(&text, &class));
    let out = ckpt.model.step(&weights, &patches);
    assert_eq!(out.head.size(), [3, 1, 7]);
    let dist = ActionDistribution::new(&out.head, &ckpt.model.log_std, 1.0);
    let actions = dist.sample();
    dist.log_prob(&actions).sum(Kind::Float).backward();
    let vars = ckpt.vs.variables();
    let with_grad = |prefix: &str| {
        vars.iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .filter(|(_, t)| {
                let g = t.grad();
                g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0
            })
            .count()
    };
    let heads = vars.keys().filter(|n| n.starts_with("hypernet.heads.")).count();
    assert_eq!(with_grad("hypernet.heads."), heads, "every head gets a gradient");
    assert!(with_grad("hypernet.blocks.") > 0, "the context encoder trains too");
    assert_eq!(with_grad("log_std"), 1);
    assert!(!vars["hypernet.text_embed.weight"].grad().defined(), "the text table is frozen");
}

#[test]
fn a_saved_checkpoint_loads_and_acts_the_same() {
    let config = HyperVlaConfig::builtin("hypervla-tiny").unwrap();
    let mut ckpt = model(&config, 10);
    train_a_little(&ckpt);
    let dir = tempfile::tempdir().unwrap();
    ckpt.save(dir.path()).unwrap();
    let mut back = Checkpoint::load(dir.path(), Device::Cpu).unwrap();
    let images = frames(2, 11);
    let instr = ["pick up the blue can", "open the top drawer"];
    let step = |c: &mut Checkpoint| {
        let w = generate(c, &instr, &images);
        let pixels = c.model.pixel_values(&images).unwrap();
        let (_, patches) = c.model.encode_frames(&pixels).unwrap();
        c.model.step(&w, &patches).head
    };
    assert!(step(&mut ckpt).equal(&step(&mut back)));
    let err = format!("{:#}", Checkpoint::load(&dir.path().join("nope"), Device::Cpu).err().unwrap());
    assert!(err.contains("config.json"), "{err}");
}

/// The shared ViT is timm's layout: the tiny OpenVLA's DINOv2 featurizer loads into it and
/// gives the same patch features.
#[test]
fn the_vision_tower_loads_timm_layout_weights() {
    let dir = tempfile::tempdir().unwrap();
    let ov = openvla::OpenVlaConfig::builtin("tiny").unwrap();
    openvla::checkpoint::init_random_with_seed(&ov, dir.path(), 12).unwrap();
    let openvla =
        openvla::load(dir.path(), openvla::LoadOptions { device: Device::Cpu, kind: Kind::Float }).unwrap();
    let ckpt = model(&HyperVlaConfig::builtin("hypervla-tiny").unwrap(), 13);
    let weights = openvla::checkpoint::weight_files(dir.path()).unwrap();
    ckpt.load_vision(&weights[0], "vision_backbone.featurizer.").unwrap();
    let images = frames(2, 14);
    let pixels = ckpt.model.pixel_values(&images).unwrap();
    let (_, ours) = ckpt.model.encode_frames(&pixels).unwrap();
    let theirs = openvla.model.vision_backbone.featurizer.forward_features(&pixels).unwrap();
    assert!((ours - theirs).abs().max().double_value(&[]) < 1e-6);
    let err = format!("{:#}", ckpt.load_vision(&weights[0], "no_such_prefix.").unwrap_err());
    assert!(err.contains("missing ViT tensors") && err.contains("no_such_prefix.cls_token"), "{err}");
}

//! Model shapes the commands accept by name beyond `openvla`'s built-ins (`small`, `medium`: CPU
//! sizes for the benchmarks), and resolving a name, config.json or checkpoint folder to a config.

use std::path::Path;

use anyhow::{bail, Result};
use openvla::checkpoint::CONFIG_FILE;
use openvla::config::{VitDims, BUILTIN_NAMES};
use openvla::OpenVlaConfig;

/// Built-in names plus `small` (defined here, for the decode benchmark).
pub const SMALL: &str = "small";

/// A built-in name, `small`, a config.json or a checkpoint folder -> (display name, config).
pub fn resolve_config(spec: &Path) -> Result<(String, OpenVlaConfig)> {
    let s = spec.to_string_lossy().to_string();
    if BUILTIN_NAMES.contains(&s.as_str()) {
        return Ok((s.clone(), OpenVlaConfig::builtin(&s)?));
    }
    if s == SMALL {
        return Ok((s, small_config()));
    }
    let file = if spec.is_dir() { spec.join(CONFIG_FILE) } else { spec.to_path_buf() };
    if !file.exists() {
        bail!(
            "unknown model config `{s}`: not a built-in ({}, {SMALL}) and no such file or folder",
            BUILTIN_NAMES.join(", ")
        );
    }
    Ok((file.display().to_string(), OpenVlaConfig::from_file(&file)?))
}

/// "small": the tiny config scaled up (112 px / patch 14 = 64 patches; towers 192 and 256 wide,
/// 6 blocks; Llama 512 hidden, 4 layers, 8 heads, MHA): ~53M parameters, still CPU-friendly.
pub fn small_config() -> OpenVlaConfig {
    let mut c = OpenVlaConfig::builtin("tiny").expect("built-in tiny config");
    c.vision_backbone_id = "dinosiglip-small-112px".into();
    c.llm_backbone_id = "llama2-small".into();
    c.timm_model_ids = vec!["small_dinov2_reg4".into(), "small_siglip".into()];
    c.image_sizes = vec![112, 112];
    let tower = |width, heads, class: bool| VitDims {
        width,
        depth: 6,
        heads,
        mlp_dim: 4 * width,
        patch_size: 14,
        num_registers: if class { 4 } else { 0 },
        class_token: class,
        layer_scale: class,
        attn_pool: !class,
    };
    let vc = c.vision_config.get_or_insert_with(Default::default);
    vc.featurizer = Some(tower(192, 6, true));
    vc.fused_featurizer = Some(tower(256, 4, false));
    let t = &mut c.text_config;
    t.hidden_size = 512;
    t.intermediate_size = 1376;
    t.num_hidden_layers = 4;
    t.num_attention_heads = 8;
    t.num_key_value_heads = None;
    c
}

/// `small`'s vision towers with an LLM ~22x the DINOv2 tower (hidden 1024, 6 layers, 75M), the
/// proportion of OpenVLA-7B (Llama-2 6.7B : DINOv2 ViT-L 0.3B): `bench actor`'s equal-backbone
/// comparison at the released model's shape, at a size a CPU can step.
pub fn medium_config() -> OpenVlaConfig {
    let mut c = small_config();
    c.llm_backbone_id = "llama2-medium".into();
    let t = &mut c.text_config;
    t.hidden_size = 1024;
    t.intermediate_size = 2752;
    t.num_hidden_layers = 6;
    t.num_attention_heads = 16;
    c
}

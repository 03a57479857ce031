//! LoRA on the LLM's linear layers, PEFT-compatible (`adapter_config.json` +
//! `adapter_model.safetensors` with keys `base_model.model.<module>.lora_{A,B}.weight`).
//!
//! Adapter tensors live in their own VarStore (named `<module>.lora_A.weight`), so the base
//! checkpoint stays loadable/savable unchanged and the optimiser can take just the adapters.
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Init, VarStore};
use tch::{Kind, Tensor};

use crate::checkpoint::write_safetensors;
use crate::openvla::OpenVla;

pub const ADAPTER_CONFIG_FILE: &str = "adapter_config.json";
pub const ADAPTER_WEIGHTS_FILE: &str = "adapter_model.safetensors";
const PEFT_PREFIX: &str = "base_model.model.";

/// The Llama linears `target_modules` defaults to (all LLM linears except lm_head).
pub const LLM_LINEARS: [&str; 7] =
    ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"];

/// PEFT `init_lora_weights`: "gaussian" (A ~ N(0, 1/r), OpenVLA's finetune.py) or true
/// (A ~ kaiming_uniform(a=sqrt 5) = U(+-1/sqrt(in))); B = 0 either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LoraInit {
    Gaussian,
    Kaiming,
}

#[derive(Debug, Clone, PartialEq)]
pub struct LoraConfig {
    pub r: i64,
    pub alpha: f64,
    pub dropout: f64,
    /// PEFT semantics: a module matches if its name equals an entry or ends with ".entry".
    /// Add "lm_head" to also adapt the output layer (peft 0.11's "all-linear" did).
    pub target_modules: Vec<String>,
    pub init: LoraInit,
    /// scaling = alpha / sqrt(r) instead of alpha / r.
    pub use_rslora: bool,
}

impl Default for LoraConfig {
    /// OpenVLA's finetune.py: r 32, alpha 16, dropout 0, gaussian init.
    fn default() -> Self {
        LoraConfig {
            r: 32,
            alpha: 16.0,
            dropout: 0.0,
            target_modules: LLM_LINEARS.iter().map(|s| s.to_string()).collect(),
            init: LoraInit::Gaussian,
            use_rslora: false,
        }
    }
}

impl LoraConfig {
    pub fn scaling(&self) -> f64 {
        if self.use_rslora {
            self.alpha / (self.r as f64).sqrt()
        } else {
            self.alpha / self.r as f64
        }
    }
    fn matches(&self, module: &str) -> bool {
        self.target_modules.iter().any(|t| module == t || module.ends_with(&format!(".{t}")))
    }
}

/// One adapter: y += dropout(x) A^T B^T * scaling.
#[derive(Debug)]
pub struct LoraAdapter {
    /// [r, in]
    pub a: Tensor,
    /// [out, r]
    pub b: Tensor,
    pub scaling: f64,
    pub dropout: f64,
    pub merged: bool,
    /// The base weight as it was before `merge_lora`, restored exactly by `unmerge_lora`
    /// ((W + d) - d is not W in floating point, and RL merges every iteration).
    unmerged_weight: Option<Tensor>,
    train: Arc<AtomicBool>,
}

impl LoraAdapter {
    /// The low-rank update for input `x`, optionally only for output rows (start, len).
    pub fn delta(&self, x: &Tensor, rows: Option<(i64, i64)>) -> Tensor {
        let x = if self.dropout > 0.0 && self.train.load(Ordering::Relaxed) {
            x.dropout(self.dropout, true)
        } else {
            x.shallow_clone()
        };
        let b = match rows {
            Some((s, n)) => self.b.narrow(0, s, n),
            None => self.b.shallow_clone(),
        };
        x.linear::<Tensor>(&self.a, None).linear::<Tensor>(&b, None) * self.scaling
    }
    /// B A * scaling, shaped like the base weight.
    pub fn delta_weight(&self) -> Tensor {
        self.b.matmul(&self.a) * self.scaling
    }
}

/// Handle on the adapters added to a model.
pub struct Lora {
    pub config: LoraConfig,
    /// Adapted module names, e.g. `language_model.model.layers.0.self_attn.q_proj`.
    pub modules: Vec<String>,
    train: Arc<AtomicBool>,
}

impl Lora {
    /// Dropout is active only in train mode (off by default).
    pub fn set_train(&self, on: bool) {
        self.train.store(on, Ordering::Relaxed);
    }
}

fn module_path<'a>(root: &nn::Path<'a>, module: &str) -> nn::Path<'a> {
    let mut parts = module.split('.');
    let first = root.sub(parts.next().unwrap_or(""));
    parts.fold(first, |p, s| p.sub(s))
}

impl OpenVla {
    /// Adds adapters (in `vs`, on the model's device) to every LLM linear matched by
    /// `config.target_modules`. Errors if nothing matches or adapters already exist.
    pub fn add_lora(&mut self, vs: &VarStore, config: &LoraConfig) -> Result<Lora> {
        ensure!(config.r > 0, "LoRA rank must be positive, got {}", config.r);
        let train = Arc::new(AtomicBool::new(false));
        let root = vs.root();
        let mut modules = Vec::new();
        for (name, lin) in self.language_model.linears_mut() {
            if !config.matches(&name) {
                continue;
            }
            ensure!(lin.lora.is_none(), "{name} already has a LoRA adapter");
            let (out_dim, in_dim) = lin.weight.size2()?;
            let p = module_path(&root, &name);
            let a_init = match config.init {
                LoraInit::Gaussian => Init::Randn { mean: 0.0, stdev: 1.0 / config.r as f64 },
                LoraInit::Kaiming => {
                    let bound = 1.0 / (in_dim as f64).sqrt();
                    Init::Uniform { lo: -bound, up: bound }
                }
            };
            let a = (&p / "lora_A").var("weight", &[config.r, in_dim], a_init);
            let b = (&p / "lora_B").var("weight", &[out_dim, config.r], Init::Const(0.0));
            lin.lora = Some(LoraAdapter {
                a,
                b,
                scaling: config.scaling(),
                dropout: config.dropout,
                merged: false,
                unmerged_weight: None,
                train: train.clone(),
            });
            modules.push(name);
        }
        ensure!(
            !modules.is_empty(),
            "LoRA target_modules {:?} match no LLM linear layer",
            config.target_modules
        );
        Ok(Lora { config: config.clone(), modules, train })
    }

    /// Folds every adapter into its base weight (W += B A s); forward then skips the adapter.
    /// The unmerged weight is kept (one copy of the adapted weights) so that `unmerge_lora`
    /// restores it bit for bit.
    pub fn merge_lora(&mut self) {
        tch::no_grad(|| {
            for (_, lin) in self.language_model.linears_mut() {
                if let Some(l) = lin.lora.as_mut().filter(|l| !l.merged) {
                    let d = l.delta_weight().to_kind(lin.weight.kind());
                    l.unmerged_weight = Some(lin.weight.copy());
                    let _ = lin.weight.g_add_(&d);
                    l.merged = true;
                }
            }
        });
    }

    /// Undoes `merge_lora`: the base weight exactly as before the merge.
    pub fn unmerge_lora(&mut self) {
        tch::no_grad(|| {
            for (_, lin) in self.language_model.linears_mut() {
                if let Some(l) = lin.lora.as_mut().filter(|l| l.merged) {
                    match l.unmerged_weight.take() {
                        Some(w) => {
                            lin.weight.copy_(&w);
                        }
                        None => {
                            let d = l.delta_weight().to_kind(lin.weight.kind());
                            let _ = lin.weight.g_sub_(&d);
                        }
                    }
                    l.merged = false;
                }
            }
        });
    }

    /// `merge_lora` or `unmerge_lora` (each a no-op where there is nothing to do): samplers run
    /// merged, training through the adapters.
    pub fn set_lora_merged(&mut self, merged: bool) {
        if merged {
            self.merge_lora();
        } else {
            self.unmerge_lora();
        }
    }

    /// Drops all adapters (merged ones stay in the weights).
    pub fn remove_lora(&mut self) {
        for (_, lin) in self.language_model.linears_mut() {
            lin.lora = None;
        }
    }
}

#[derive(Serialize, Deserialize)]
struct PeftConfigJson {
    peft_type: String,
    r: i64,
    lora_alpha: f64,
    lora_dropout: f64,
    /// A list, or a string: "all-linear" (read as the LLM linears) or a regex (unsupported).
    target_modules: serde_json::Value,
    #[serde(default = "d_init")]
    init_lora_weights: serde_json::Value,
    #[serde(default)]
    use_rslora: bool,
    #[serde(default)]
    bias: Option<String>,
    #[serde(default)]
    base_model_name_or_path: Option<String>,
    #[serde(default)]
    fan_in_fan_out: bool,
    #[serde(default)]
    use_dora: bool,
    #[serde(default)]
    task_type: Option<String>,
    #[serde(default)]
    inference_mode: bool,
    #[serde(default)]
    modules_to_save: Option<Vec<String>>,
}

fn d_init() -> serde_json::Value {
    serde_json::Value::Bool(true)
}

/// Which model the PEFT keys address: the whole OpenVLA (`base_model.model.language_model.model.
/// layers...`, as OpenVLA's own fine-tuning writes them) or the Llama alone, as a transformers
/// `LlamaForCausalLM` (`base_model.model.model.layers...`, `base_model.model.lm_head...`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeftBase {
    OpenVla,
    Llama,
}

/// The LLM's module prefix in OpenVLA, dropped for `PeftBase::Llama`.
const LLM_PREFIX: &str = "language_model.";

/// Writes the adapters of `vs` in PEFT format (f32 unless `kind` says otherwise), keyed for
/// `base`.
pub fn export_peft(
    dir: impl AsRef<Path>,
    vs: &VarStore,
    lora: &Lora,
    base_model: &str,
    base: PeftBase,
    kind: Option<Kind>,
) -> Result<()> {
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let c = &lora.config;
    let cfg = PeftConfigJson {
        peft_type: "LORA".into(),
        r: c.r,
        lora_alpha: c.alpha,
        lora_dropout: c.dropout,
        target_modules: c.target_modules.clone().into(),
        init_lora_weights: match c.init {
            LoraInit::Gaussian => "gaussian".into(),
            LoraInit::Kaiming => true.into(),
        },
        use_rslora: c.use_rslora,
        bias: Some("none".into()),
        base_model_name_or_path: Some(base_model.into()),
        fan_in_fan_out: false,
        use_dora: false,
        // PeftModel.from_pretrained then wraps a LlamaForCausalLM as PeftModelForCausalLM.
        task_type: (base == PeftBase::Llama).then(|| "CAUSAL_LM".to_string()),
        inference_mode: true,
        modules_to_save: None,
    };
    std::fs::write(dir.join(ADAPTER_CONFIG_FILE), serde_json::to_string_pretty(&cfg)?)?;
    let mut named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| {
            let t = t.detach();
            let module = match base {
                PeftBase::OpenVla => n.as_str(),
                PeftBase::Llama => n.strip_prefix(LLM_PREFIX).with_context(|| {
                    format!("adapter {n} is outside the language model: no Llama PEFT key for it")
                })?,
            };
            Ok((format!("{PEFT_PREFIX}{module}"), kind.map_or(t.shallow_clone(), |k| t.to_kind(k))))
        })
        .collect::<Result<_>>()?;
    named.sort_by(|a, b| a.0.cmp(&b.0));
    write_safetensors(&dir.join(ADAPTER_WEIGHTS_FILE), &named)
}

/// Reads a PEFT LoRA adapter folder, adds matching adapters to `model` (variables in `vs`) and
/// loads their weights strictly (missing/unexpected/wrong-shape errors as for checkpoints).
pub fn import_peft(dir: impl AsRef<Path>, model: &mut OpenVla, vs: &VarStore) -> Result<Lora> {
    let dir = dir.as_ref();
    let cpath = dir.join(ADAPTER_CONFIG_FILE);
    let s = std::fs::read_to_string(&cpath).with_context(|| format!("reading {}", cpath.display()))?;
    let pc: PeftConfigJson =
        serde_json::from_str(&s).with_context(|| format!("parsing {}", cpath.display()))?;
    if pc.peft_type != "LORA" {
        bail!("{}: peft_type {} is not LORA", cpath.display(), pc.peft_type);
    }
    if pc.use_dora || pc.fan_in_fan_out {
        bail!("{}: DoRA / fan_in_fan_out adapters are not supported", cpath.display());
    }
    let target_modules = match &pc.target_modules {
        serde_json::Value::String(s) if s == "all-linear" => {
            LLM_LINEARS.iter().map(|s| s.to_string()).collect()
        }
        serde_json::Value::Array(a) => a
            .iter()
            .map(|v| v.as_str().map(String::from))
            .collect::<Option<Vec<_>>>()
            .with_context(|| format!("{}: target_modules must be strings", cpath.display()))?,
        v => bail!("{}: target_modules {v} not supported (use a list of module names)", cpath.display()),
    };
    let config = LoraConfig {
        r: pc.r,
        alpha: pc.lora_alpha,
        dropout: pc.lora_dropout,
        target_modules,
        init: if pc.init_lora_weights == "gaussian" { LoraInit::Gaussian } else { LoraInit::Kaiming },
        use_rslora: pc.use_rslora,
    };
    let lora = model.add_lora(vs, &config)?;
    // PEFT keys carry the `base_model.model.` prefix (older files also the adapter name);
    // adapters written for the Llama alone lack the `language_model.` prefix.
    let wpath = dir.join(ADAPTER_WEIGHTS_FILE);
    crate::checkpoint::load_weights_renamed(vs, std::slice::from_ref(&wpath), |n| {
        let n = n.strip_prefix(PEFT_PREFIX).unwrap_or(n).replace(".default.", ".");
        if n.starts_with(LLM_PREFIX) {
            n
        } else {
            format!("{LLM_PREFIX}{n}")
        }
    })
    .with_context(|| format!("loading {}", wpath.display()))?;
    Ok(lora)
}

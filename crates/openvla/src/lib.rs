//! OpenVLA in tch: DINOv2 + SigLIP vision towers, fused-GELU-MLP projector, Llama-2 with action
//! tokens; HF-layout checkpoints; batched action sampling and scoring for RL.
//!
//! Module per component, named like the checkpoint's tensors (`vision_backbone.*`,
//! `projector.*`, `language_model.*`), so loading is a walk over VarStore names.
pub mod action_tokenizer;
pub mod checkpoint;
pub mod config;
pub mod layers;
pub mod llama;
pub mod lora;
pub mod openvla;
pub mod optim;
pub mod preprocess;
pub mod projector;
pub mod value_head;
pub mod vision;

pub use action_tokenizer::{actions_from_tokens, libero_gripper, unnormalize, ActionTokenizer};
pub use checkpoint::{
    init_random, init_random_builtin, init_random_with, load, save, Checkpoint, CheckpointError, LoadOptions,
    SaveOptions,
};
pub use config::{OpenVlaConfig, TextConfig, VitDims};
pub use lora::{export_peft, import_peft, Lora, LoraConfig, LoraInit, PeftBase};
pub use openvla::{time_stage, ActionOutput, OpenVla, SampleOptions, SampleTimings};
pub use preprocess::{preprocess_images, prompt_text, PromptBatch, PromptTokenizer};
pub use value_head::ValueHead;

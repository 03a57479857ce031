"""The transformers + peft side of the PEFT export test.

Builds a `LlamaForCausalLM` from the `language_model.*` tensors of a HF OpenVLA folder (the same
key mapping as crates/openvla/tests/py/make_reference.py), loads a PEFT adapter folder onto it
with `PeftModel.from_pretrained`, merges it, and writes the logits on the given token ids:
  base_logits    the Llama without the adapter,
  peft_logits    the PeftModel (adapter active, unmerged),
  merged_logits  after merge_and_unload().
Usage: peft_export_ref.py BASE_DIR ADAPTER_DIR IDS.safetensors OUT.safetensors
"""
import json
import os
import sys

import torch
from peft import PeftModel
from safetensors.torch import load_file, save_file
from transformers import LlamaConfig, LlamaForCausalLM

base_dir, adapter_dir, ids_file, out_file = sys.argv[1:5]
with open(os.path.join(base_dir, "config.json")) as f:
    tc = json.load(f)["text_config"]
# transformers.LlamaConfig defaults fill what the OpenVLA config leaves out, as in the project.
cfg = LlamaConfig(**{k: v for k, v in tc.items() if k != "model_type"})
cfg.tie_word_embeddings = False
cfg._attn_implementation = "eager"

index = os.path.join(base_dir, "model.safetensors.index.json")
if os.path.exists(index):
    with open(index) as f:
        files = sorted(set(json.load(f)["weight_map"].values()))
else:
    files = ["model.safetensors"]
sd = {}
for name in files:
    sd.update(load_file(os.path.join(base_dir, name)))
llm_sd = {k[len("language_model."):]: v.float() for k, v in sd.items() if k.startswith("language_model.")}
llm = LlamaForCausalLM(cfg)
llm.load_state_dict(llm_sd, strict=True)
llm.eval()

ids = load_file(ids_file)["input_ids"]
with torch.no_grad():
    base = llm(input_ids=ids).logits
    model = PeftModel.from_pretrained(llm, adapter_dir)
    model.eval()
    n_lora = sum(1 for n, _ in model.named_parameters() if "lora_" in n)
    assert n_lora > 0, "peft loaded no LoRA weights"
    peft_logits = model(input_ids=ids).logits
    merged = model.merge_and_unload()
    merged_logits = merged(input_ids=ids).logits
save_file({"base_logits": base.contiguous(), "peft_logits": peft_logits.contiguous(),
           "merged_logits": merged_logits.contiguous()}, out_file)
print("ok", n_lora, "lora tensors")

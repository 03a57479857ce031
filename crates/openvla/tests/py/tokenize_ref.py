"""Reference prompt ids: Python `tokenizers` on a tokenizer.json, OpenVLA prompt + 29871 rule.

argv: tokenizer.json, instructions.json (list of str), out.json (list of id lists).
"""
import json
import sys

from tokenizers import Tokenizer

tok = Tokenizer.from_file(sys.argv[1])
out = []
for inst in json.load(open(sys.argv[2])):
    prompt = f"In: What action should the robot take to {inst.lower()}?\nOut:"
    ids = tok.encode(prompt, add_special_tokens=True).ids
    if ids[-1] != 29871:
        ids.append(29871)
    out.append(ids)
json.dump(out, open(sys.argv[3], "w"))

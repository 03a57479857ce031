"""PIL reference for the image path: argv[1] safetensors with "images" uint8 [B,H,W,3];
writes "resized" uint8 [B,S,S,3] (PIL BICUBIC squash to S=argv[3]) to argv[2]."""
import sys

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

imgs = load_file(sys.argv[1])["images"].numpy()
s = int(sys.argv[3])
out = np.stack([np.asarray(Image.fromarray(im).resize((s, s), Image.BICUBIC)) for im in imgs])
save_file({"resized": torch.from_numpy(out.copy())}, sys.argv[2])

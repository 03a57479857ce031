//! The event files are read back by the real TensorBoard (its Python `EventAccumulator`).

use std::path::PathBuf;
use std::process::Command;

use trainer::run::tensorboard::EventWriter;

fn python() -> PathBuf {
    let venv = std::env::var_os("VLA_RL_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv"));
    venv.join("bin/python")
}

#[test]
fn scalars_and_images_read_back_with_tensorboard() {
    let dir = std::env::temp_dir().join(format!("vla-rl-tb-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut writer = EventWriter::create(&dir).unwrap();
    for step in 0..5 {
        writer.add_scalar("rollout/success_rate", 0.1 * step as f32, step).unwrap();
        writer.add_scalar("loss/policy", -(step as f32), step).unwrap();
    }
    // A 4x6 image: left half red, right half blue.
    let rgb: Vec<u8> = (0..4 * 6).flat_map(|i| if i % 6 < 3 { [255, 0, 0] } else { [0, 0, 255] }).collect();
    writer.add_image("eval/frames", &rgb, 4, 6, 3).unwrap();
    assert!(writer.add_image("bad", &rgb[..5], 4, 6, 0).is_err());
    writer.flush().unwrap();

    let script = r#"
import sys, io
import numpy as np
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"images": 0, "scalars": 0})
acc.Reload()
tags = acc.Tags()
s = [(e.step, round(e.value, 5)) for e in acc.Scalars("rollout/success_rate")]
p = [(e.step, e.value) for e in acc.Scalars("loss/policy")]
img = acc.Images("eval/frames")[0]
a = np.array(Image.open(io.BytesIO(img.encoded_image_string)))
print(s); print(p); print(img.step, img.height, img.width, a.shape, a[0, 0].tolist(), a[3, 5].tolist())
"#;
    let out = Command::new(python()).arg("-c").arg(script).arg(&dir).output().expect("running python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines[0], "[(0, 0.0), (1, 0.1), (2, 0.2), (3, 0.3), (4, 0.4)]");
    assert_eq!(lines[1], "[(0, -0.0), (1, -1.0), (2, -2.0), (3, -3.0), (4, -4.0)]");
    assert_eq!(lines[2], "3 4 6 (4, 6, 3) [255, 0, 0] [0, 0, 255]");
    let _ = std::fs::remove_dir_all(&dir);
}

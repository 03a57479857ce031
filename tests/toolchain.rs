//! The toolchain itself, proven end to end: libtorch with autograd, the embedded Python with
//! MuJoCo rendering offscreen through EGL, and NumPy buffers crossing into tch tensors.

use pyo3::prelude::*;
use pyo3::types::PyDict;
use rollout::python::{self, numpy_to_tensor};
use tch::{nn, nn::Module, Device, Kind, Tensor};

/// A linear layer's autograd gradient agrees with central finite differences (f64).
#[test]
fn tch_linear_gradient_matches_finite_differences() {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let linear = nn::linear(vs.root() / "fc", 5, 3, Default::default());
    vs.root().set_kind(Kind::Double);
    let x = Tensor::randn([4, 5], (Kind::Double, Device::Cpu));
    let target = Tensor::randn([4, 3], (Kind::Double, Device::Cpu));
    // A nonlinear loss, so the check covers more than the linear layer's closed form.
    let loss_of = |m: &nn::Linear| (m.forward(&x) - &target).tanh().pow_tensor_scalar(2).sum(Kind::Double);

    let loss = loss_of(&linear);
    loss.backward();
    let analytic = linear.ws.grad().copy();
    assert!(analytic.abs().max().double_value(&[]) > 1e-3, "gradient is unexpectedly ~0");

    let eps = 1e-6;
    let numeric = Tensor::zeros([3, 5], (Kind::Double, Device::Cpu));
    for i in 0..3 {
        for j in 0..5 {
            let old = linear.ws.double_value(&[i, j]);
            tch::no_grad(|| {
                let _ = linear.ws.get(i).get(j).fill_(old + eps);
                let plus = loss_of(&linear).double_value(&[]);
                let _ = linear.ws.get(i).get(j).fill_(old - eps);
                let minus = loss_of(&linear).double_value(&[]);
                let _ = linear.ws.get(i).get(j).fill_(old);
                let _ = numeric.get(i).get(j).fill_((plus - minus) / (2.0 * eps));
            });
        }
    }
    let max_diff = (&analytic - &numeric).abs().max().double_value(&[]);
    assert!(max_diff < 1e-7, "autograd vs finite differences: max |diff| = {max_diff}");
}

const RED_BOX_SCENE: &str = r#"
import mujoco, numpy as np
xml = """
<mujoco>
  <visual><global offwidth="64" offheight="64"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" diffuse="1 1 1"/>
    <camera name="front" pos="0 -1.2 0.3" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <body name="box" pos="0 0 0.3">
      <freejoint/>
      <geom type="box" size="0.12 0.12 0.12" rgba="1 0 0 1"/>
    </body>
    <geom type="plane" pos="0 0 -0.5" size="2 2 0.1" rgba="0.2 0.2 0.9 1"/>
  </worldbody>
</mujoco>
"""
model = mujoco.MjModel.from_xml_string(xml)
data = mujoco.MjData(model)
for _ in range(10):
    mujoco.mj_step(model, data)
renderer = mujoco.Renderer(model, 64, 64)
renderer.update_scene(data, camera="front")
image = renderer.render()
box_z = float(data.body("box").xpos[2])
"#;

/// MuJoCo through the embedded interpreter: the box falls under gravity while stepped, and the
/// offscreen EGL frame shows it red in the centre with the background elsewhere.
#[test]
fn mujoco_steps_and_renders_offscreen_with_egl() {
    python::init().expect("python init");
    Python::attach(|py| {
        let scope = PyDict::new(py);
        py.run(&std::ffi::CString::new(RED_BOX_SCENE).unwrap(), Some(&scope), None)
            .expect("the MuJoCo script ran");
        let box_z: f64 = scope.get_item("box_z").unwrap().unwrap().extract().unwrap();
        assert!(box_z < 0.3, "the box did not move under gravity: z = {box_z}");

        let image = numpy_to_tensor(&scope.get_item("image").unwrap().unwrap()).unwrap();
        assert_eq!(image.size(), [64, 64, 3]);
        assert_eq!(image.kind(), Kind::Uint8);
        let pixel = |r: i64, c: i64| -> [i64; 3] {
            let p = image.get(r).get(c);
            [p.int64_value(&[0]), p.int64_value(&[1]), p.int64_value(&[2])]
        };
        for (r, c) in [(30, 30), (33, 33), (30, 34)] {
            let [red, green, blue] = pixel(r, c);
            assert!(
                red > 120 && red > green + 80 && red > blue + 80,
                "centre ({r},{c}) not red: {:?}",
                pixel(r, c)
            );
        }
        for (r, c) in [(1, 1), (62, 1), (1, 62)] {
            let [red, green, blue] = pixel(r, c);
            assert!(
                red < green + 40 || red < blue + 40,
                "corner ({r},{c}) is red ({red},{green},{blue}): the box is not where the camera looks"
            );
        }
    });
}

/// A NumPy array crosses as one buffer: values, shape and dtype survive, for several dtypes; a
/// non-contiguous view is refused rather than silently copied element by element.
#[test]
fn numpy_array_becomes_a_tensor_without_a_python_copy_loop() {
    python::init().expect("python init");
    Python::attach(|py| {
        let np = py.import("numpy").unwrap();
        let a = np.getattr("arange").unwrap().call1((2 * 3 * 1000,)).unwrap();
        let a = a.call_method1("astype", ("float32",)).unwrap();
        let a = a.call_method1("reshape", ((2, 3, 1000),)).unwrap();
        let t = numpy_to_tensor(&a).unwrap();
        assert_eq!(t.size(), [2, 3, 1000]);
        assert_eq!(t.kind(), Kind::Float);
        let expected = Tensor::arange(6000, (Kind::Float, Device::Cpu)).view([2, 3, 1000]);
        assert!(t.equal(&expected));

        for (dtype, kind) in [("uint8", Kind::Uint8), ("int64", Kind::Int64), ("float64", Kind::Double)] {
            let b = np.getattr("ones").unwrap().call1(((4, 5), dtype)).unwrap();
            let t = numpy_to_tensor(&b).unwrap();
            assert_eq!((t.size(), t.kind()), (vec![4, 5], kind), "dtype {dtype}");
            assert_eq!(t.sum(Kind::Double).double_value(&[]), 20.0);
        }

        let transposed = a.getattr("T").unwrap();
        let err = numpy_to_tensor(&transposed).unwrap_err();
        assert!(err.to_string().contains("not C-contiguous"), "{err}");
    });
}

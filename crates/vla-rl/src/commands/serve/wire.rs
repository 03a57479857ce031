//! The request and response bodies of OpenVLA's deploy server (`vla-scripts/deploy.py`): JSON
//! with numpy arrays in json-numpy's encoding, `{"__numpy__": base64 of the raw C-order bytes,
//! "dtype": numpy's descr ("|u1", "<f8"), "shape": [..]}`.

use anyhow::{bail, ensure, Context, Result};
use base64::Engine;
use serde_json::{json, Value};

/// Larger images are refused (a 4096 x 4096 RGB frame is 48 MiB).
pub const MAX_SIDE: usize = 4096;

/// An RGB uint8 image, row-major [height, width, 3].
pub struct Image {
    pub height: usize,
    pub width: usize,
    pub pixels: Vec<u8>,
}

/// One parsed `POST /act` body.
pub struct ActRequest {
    pub image: Image,
    pub instruction: String,
    pub unnorm_key: Option<String>,
    /// The body was `{"encoded": "<json>"}` (json-numpy as a string): the answer is encoded
    /// the same way.
    pub double_encoded: bool,
}

/// Parses a request body; the error is the reason the client gets with a 400.
pub fn parse_act(body: &[u8]) -> Result<ActRequest> {
    let v: Value = serde_json::from_slice(body).context("the body is not JSON")?;
    let (v, double_encoded) = match v.get("encoded") {
        Some(e) => {
            let obj = v.as_object().expect("has a key");
            ensure!(obj.len() == 1, "an `encoded` body must have no other field");
            let s = e.as_str().context("`encoded` must be a string holding the JSON payload")?;
            (serde_json::from_str(s).context("`encoded` does not hold JSON")?, true)
        }
        None => (v, false),
    };
    let obj = v.as_object().context("the body must be a JSON object {image, instruction, unnorm_key?}")?;
    for key in obj.keys() {
        ensure!(
            matches!(key.as_str(), "image" | "instruction" | "unnorm_key"),
            "unknown field `{key}` (expected image, instruction, unnorm_key)"
        );
    }
    let image = decode_image(obj.get("image").context("missing field `image`")?)?;
    let instruction = match obj.get("instruction") {
        Some(Value::String(s)) if !s.trim().is_empty() => s.clone(),
        Some(Value::String(_)) => bail!("`instruction` is empty"),
        Some(other) => bail!("`instruction` must be a string, got {}", kind(other)),
        None => bail!("missing field `instruction`"),
    };
    let unnorm_key = match obj.get("unnorm_key") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(other) => bail!("`unnorm_key` must be a string or null, got {}", kind(other)),
    };
    Ok(ActRequest { image, instruction, unnorm_key, double_encoded })
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn check_shape(shape: &[usize]) -> Result<(usize, usize)> {
    match *shape {
        [h, w, 3] if h > 0 && w > 0 && h <= MAX_SIDE && w <= MAX_SIDE => Ok((h, w)),
        [h, w, 3] => bail!("`image` is {h}x{w}: each side must be 1..={MAX_SIDE}"),
        _ => bail!("`image` must be an RGB array of shape [height, width, 3], got shape {shape:?}"),
    }
}

/// A json-numpy uint8 array, or (for clients without json-numpy) nested lists of 0..=255.
fn decode_image(v: &Value) -> Result<Image> {
    if let Some(obj) = v.as_object().filter(|o| o.contains_key("__numpy__")) {
        let dtype =
            obj.get("dtype").and_then(Value::as_str).context("`image`: json-numpy array without a dtype")?;
        ensure!(
            matches!(dtype, "|u1" | "<u1" | "=u1" | "u1" | "uint8"),
            "`image` must be uint8 (dtype |u1), got dtype {dtype}"
        );
        let shape: Vec<usize> = obj
            .get("shape")
            .and_then(Value::as_array)
            .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect::<Option<_>>())
            .context("`image`: json-numpy array without an integer shape list")?;
        let (height, width) = check_shape(&shape)?;
        let data = obj["__numpy__"].as_str().context("`image`: `__numpy__` must be a base64 string")?;
        let pixels = base64::engine::general_purpose::STANDARD
            .decode(data)
            .context("`image`: `__numpy__` is not valid base64")?;
        ensure!(
            pixels.len() == height * width * 3,
            "`image`: {} bytes of data for shape {shape:?} ({} expected)",
            pixels.len(),
            height * width * 3
        );
        return Ok(Image { height, width, pixels });
    }
    let rows =
        v.as_array().context("`image` must be a json-numpy uint8 array (or nested lists [H][W][3])")?;
    let height = rows.len();
    let width = rows.first().and_then(Value::as_array).map_or(0, Vec::len);
    check_shape(&[height, width, 3])?;
    let mut pixels = Vec::with_capacity(height * width * 3);
    for (i, row) in rows.iter().enumerate() {
        let row = row.as_array().filter(|r| r.len() == width).with_context(|| {
            format!("`image` row {i} is not a list of {width} pixels (rows must have equal lengths)")
        })?;
        for px in row {
            let px =
                px.as_array().filter(|p| p.len() == 3).context("`image`: every pixel must be [r, g, b]")?;
            for c in px {
                let c = c
                    .as_u64()
                    .filter(|&c| c <= 255)
                    .context("`image`: channel values must be integers 0..=255")?;
                pixels.push(c as u8);
            }
        }
    }
    Ok(Image { height, width, pixels })
}

/// The action as json-numpy: float64 [7] (upstream's `predict_action` returns a float64 array).
pub fn encode_action(action: &[f64]) -> Value {
    let bytes: Vec<u8> = action.iter().flat_map(|x| x.to_le_bytes()).collect();
    json!({
        "__numpy__": base64::engine::general_purpose::STANDARD.encode(bytes),
        "dtype": "<f8",
        "shape": [action.len()],
    })
}

/// The response body for `request`: the json-numpy action, or for a double-encoded request a
/// JSON string holding it.
pub fn act_response(action: &[f64], double_encoded: bool) -> String {
    let v = encode_action(action);
    if double_encoded {
        Value::String(v.to_string()).to_string()
    } else {
        v.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b64(bytes: &[u8]) -> String {
        base64::engine::general_purpose::STANDARD.encode(bytes)
    }

    #[test]
    fn json_numpy_images_and_nested_lists_decode_alike() {
        let raw: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8 * 10).collect();
        let body = json!({"image": {"__numpy__": b64(&raw), "dtype": "|u1", "shape": [2, 3, 3]},
                          "instruction": "lift the can"});
        let r = parse_act(body.to_string().as_bytes()).unwrap();
        assert_eq!((r.image.height, r.image.width), (2, 3));
        assert_eq!(r.image.pixels, raw);
        let nested: Vec<Vec<Vec<u8>>> =
            (0..2).map(|y| (0..3).map(|x| raw[(y * 3 + x) * 3..][..3].to_vec()).collect()).collect();
        let body = json!({"image": nested, "instruction": "lift the can", "unnorm_key": null});
        assert_eq!(parse_act(body.to_string().as_bytes()).unwrap().image.pixels, raw);
        let inner = json!({"image": nested, "instruction": "x", "unnorm_key": "k"}).to_string();
        let r = parse_act(json!({ "encoded": inner }).to_string().as_bytes()).unwrap();
        assert!(r.double_encoded);
        assert_eq!(r.unnorm_key.as_deref(), Some("k"));
    }

    #[test]
    fn bad_bodies_say_why() {
        let img = json!({"__numpy__": b64(&[0; 12]), "dtype": "|u1", "shape": [2, 2, 3]});
        let cases = [
            (b"not json".to_vec(), "not JSON"),
            (json!({"instruction": "x"}).to_string().into_bytes(), "missing field `image`"),
            (json!({"image": img}).to_string().into_bytes(), "missing field `instruction`"),
            (json!({"image": img, "instruction": 3}).to_string().into_bytes(), "must be a string"),
            (json!({"image": img, "instruction": "x", "extra": 1}).to_string().into_bytes(), "unknown field `extra`"),
            (
                json!({"image": {"__numpy__": b64(&[0; 8]), "dtype": "<f4", "shape": [2]}, "instruction": "x"})
                    .to_string()
                    .into_bytes(),
                "must be uint8",
            ),
            (
                json!({"image": {"__numpy__": b64(&[0; 12]), "dtype": "|u1", "shape": [4, 3]}, "instruction": "x"})
                    .to_string()
                    .into_bytes(),
                "shape [height, width, 3]",
            ),
            (
                json!({"image": {"__numpy__": b64(&[0; 11]), "dtype": "|u1", "shape": [2, 2, 3]}, "instruction": "x"})
                    .to_string()
                    .into_bytes(),
                "11 bytes",
            ),
        ];
        for (body, want) in cases {
            let e = format!("{:#}", parse_act(&body).err().expect("should fail"));
            assert!(e.contains(want), "{e} (expected {want})");
        }
    }

    #[test]
    fn the_action_is_float64_json_numpy() {
        let v = encode_action(&[1.5, -2.0]);
        assert_eq!(v["dtype"], "<f8");
        assert_eq!(v["shape"], json!([2]));
        let bytes =
            base64::engine::general_purpose::STANDARD.decode(v["__numpy__"].as_str().unwrap()).unwrap();
        assert_eq!(f64::from_le_bytes(bytes[..8].try_into().unwrap()), 1.5);
        let s: String = serde_json::from_str(&act_response(&[1.0], true)).unwrap();
        assert_eq!(serde_json::from_str::<Value>(&s).unwrap()["dtype"], "<f8");
    }
}

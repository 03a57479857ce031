//! Exact checksums of weights: equal on two ranks if and only if (up to a 64-bit collision)
//! every variable has the same name, shape, kind and bytes.

use tch::{nn::VarStore, Device, Tensor};

const PRIME: u64 = 0x0000_0100_0000_01B3;
const OFFSET: u64 = 0xCBF2_9CE4_8422_2325;

fn mix(h: u64, word: u64) -> u64 {
    // FNV-1a on 8-byte words, with a final avalanche per word so nearby values spread.
    let x = (h ^ word).wrapping_mul(PRIME);
    x ^ (x >> 29)
}

/// The checksum of `bytes`, chained onto `h` (0 to start).
pub fn hash_bytes(mut h: u64, bytes: &[u8]) -> u64 {
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        h = mix(h, u64::from_le_bytes(c.try_into().expect("8 bytes")));
    }
    let rest = chunks.remainder();
    let mut last = [0u8; 8];
    last[..rest.len()].copy_from_slice(rest);
    mix(mix(h, u64::from_le_bytes(last)), bytes.len() as u64)
}

/// The checksum of one tensor's name, kind, shape and bytes, chained onto `h`.
pub fn hash_tensor(h: u64, name: &str, t: &Tensor) -> u64 {
    let t = t.detach().to_device(Device::Cpu).contiguous();
    let mut h = hash_bytes(h, name.as_bytes());
    h = hash_bytes(h, format!("{:?}{:?}", t.kind(), t.size()).as_bytes());
    let len = t.numel() * t.kind().elt_size_in_bytes();
    if len == 0 {
        return h;
    }
    // SAFETY: `t` is a contiguous CPU tensor of `len` bytes, alive for the borrow.
    let bytes = unsafe { std::slice::from_raw_parts(t.data_ptr() as *const u8, len) };
    hash_bytes(h, bytes)
}

/// The checksum of every variable of `vs` (trainable or frozen), in name order.
pub fn checksum(vs: &VarStore) -> u64 {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.iter().fold(OFFSET, |h, (name, t)| hash_tensor(h, name, t))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Kind};

    #[test]
    fn equal_weights_equal_checksums_and_one_bit_changes_it() {
        let make = |seed| {
            tch::manual_seed(seed);
            let vs = nn::VarStore::new(Device::Cpu);
            let _ = nn::linear(vs.root() / "a", 3, 5, Default::default());
            let _ = vs.root().zeros("b", &[7]);
            vs
        };
        let (x, y) = (make(1), make(1));
        assert_eq!(checksum(&x), checksum(&y));
        assert_ne!(checksum(&x), checksum(&make(2)));
        tch::no_grad(|| {
            let b = y.variables()["b"].shallow_clone();
            let _ = b.get(6).fill_(1.0);
        });
        assert_ne!(checksum(&x), checksum(&y));
        // Same bytes under another kind or shape are other weights.
        let t = Tensor::zeros([4], (Kind::Float, Device::Cpu));
        assert_ne!(hash_tensor(0, "t", &t), hash_tensor(0, "t", &t.view([2, 2])));
        assert_ne!(hash_tensor(0, "t", &t), hash_tensor(0, "t", &t.view_dtype(Kind::Int)));
    }
}

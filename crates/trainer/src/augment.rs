//! Image augmentation for behaviour cloning: random shifts (DrQ, Kostrikov et al. 2020). A
//! policy trained on a few hundred layouts otherwise learns each layout's pixels rather than
//! where things are; a shift of a few pixels keeps every object in view and every label true.

use rand::Rng;
use tch::{Kind, Tensor};

/// One (dy, dx) per image of a batch of `n`, uniform on [-px, px]². Every rank draws the whole
/// global batch's offsets from the same stream and applies its slice, so ranks stay in step.
/// `px = 0`: all (0, 0), and `rng` is not drawn from (runs without augmentation keep their
/// random stream).
pub fn draw_shifts(n: usize, px: u32, rng: &mut impl Rng) -> Vec<(i64, i64)> {
    let px = i64::from(px);
    if px == 0 {
        return vec![(0, 0); n];
    }
    (0..n).map(|_| (rng.random_range(-px..=px), rng.random_range(-px..=px))).collect()
}

/// uint8 images [B, H, W, C], image i moved by `offsets[i]` = (dy, dx): output pixel (y, x) is
/// input pixel (y + dy, x + dx), clamped to the image (the nearest edge repeats).
pub fn shift(images: &Tensor, offsets: &[(i64, i64)]) -> Tensor {
    let size = images.size();
    assert_eq!(size[0], offsets.len() as i64, "{} offsets for {} images", offsets.len(), size[0]);
    if offsets.iter().all(|&o| o == (0, 0)) {
        return images.shallow_clone();
    }
    let (h, w) = (size[1], size[2]);
    let along = |n: i64, d: i64| (Tensor::arange(n, (Kind::Int64, images.device())) + d).clamp(0, n - 1);
    let shifted: Vec<Tensor> = offsets
        .iter()
        .enumerate()
        .map(|(i, &(dy, dx))| {
            images.get(i as i64).index_select(0, &along(h, dy)).index_select(1, &along(w, dx))
        })
        .collect();
    Tensor::stack(&shifted, 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Image k of the batch: pixel (y, x) holds 10 y + x in every channel.
    fn ramp(b: i64, n: i64) -> Tensor {
        let y = Tensor::arange(n, (Kind::Int64, tch::Device::Cpu)).view([n, 1, 1]) * 10;
        let x = Tensor::arange(n, (Kind::Int64, tch::Device::Cpu)).view([1, n, 1]);
        (y + x).expand([n, n, 3], false).unsqueeze(0).expand([b, n, n, 3], false).to_kind(Kind::Uint8)
    }

    #[test]
    fn each_image_moves_by_its_own_offset_within_the_bound_edges_repeated() {
        let (b, n, px) = (64, 8, 2);
        let offsets = draw_shifts(b as usize, px as u32, &mut ChaCha8Rng::seed_from_u64(0));
        let out = shift(&ramp(b, n), &offsets);
        assert_eq!(out.size(), [b, n, n, 3]);
        let mut seen = std::collections::BTreeSet::new();
        for i in 0..b {
            // The centre pixel (4, 4) now shows (4 + dy, 4 + dx): read the offset back.
            let c = out.int64_value(&[i, 4, 4, 0]);
            let (dy, dx) = (c / 10 - 4, c % 10 - 4);
            assert!(dy.abs() <= px && dx.abs() <= px, "image {i}: offset ({dy}, {dx}) beyond {px}");
            assert_eq!((dy, dx), offsets[i as usize]);
            seen.insert((dy, dx));
            for (y, x) in [(0, 0), (n - 1, n - 1), (0, n - 1), (3, 5)] {
                let want = 10 * (y + dy).clamp(0, n - 1) + (x + dx).clamp(0, n - 1);
                assert_eq!(out.int64_value(&[i, y, x, 2]), want, "image {i} at ({y}, {x})");
            }
        }
        assert!(seen.len() > 10, "64 draws gave only {} offsets: {seen:?}", seen.len());
    }

    #[test]
    fn no_shift_leaves_the_images_and_the_random_stream_alone() {
        let images = ramp(3, 8);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let offsets = draw_shifts(3, 0, &mut rng);
        assert!(shift(&images, &offsets).equal(&images));
        assert_eq!(rng.random::<u64>(), ChaCha8Rng::seed_from_u64(5).random::<u64>());
    }
}

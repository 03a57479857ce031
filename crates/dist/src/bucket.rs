//! Flat buckets: the tensors of one collective, grouped by (dtype, device) and packed into
//! contiguous buffers of at most `bucket_bytes` each, so a step's many small gradients cost a
//! few collectives, not one per tensor (what DDP does, with its 25 MB buckets).

use tch::{Device, Kind, Tensor};

/// One collective's share of a tensor list: tensors `members` (indices into the list), all of
/// one kind and device, `numel` elements in all.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Bucket {
    pub kind: Kind,
    pub device: Device,
    pub members: Vec<usize>,
    pub numel: usize,
}

impl Bucket {
    pub fn bytes(&self) -> usize {
        self.numel * self.kind.elt_size_in_bytes()
    }
}

/// The buckets of `tensors`, from (kind, device, numel) each: by (kind, device) in order of
/// first appearance, then in list order, a new bucket whenever the next tensor would take the
/// current one past `bucket_bytes` (a tensor larger than that is a bucket of its own). Empty
/// tensors take part in no bucket. Every rank plans the same buckets from the same list.
pub fn plan(tensors: &[(Kind, Device, usize)], bucket_bytes: usize) -> Vec<Bucket> {
    let mut keys: Vec<(Kind, Device)> = Vec::new();
    for &(kind, device, _) in tensors {
        if !keys.contains(&(kind, device)) {
            keys.push((kind, device));
        }
    }
    let mut buckets = Vec::new();
    for (kind, device) in keys {
        let mut current = Bucket { kind, device, members: Vec::new(), numel: 0 };
        for (i, &(k, d, numel)) in tensors.iter().enumerate() {
            if (k, d) != (kind, device) || numel == 0 {
                continue;
            }
            let bytes = numel * kind.elt_size_in_bytes();
            if !current.members.is_empty() && current.bytes() + bytes > bucket_bytes {
                buckets.push(std::mem::replace(
                    &mut current,
                    Bucket { kind, device, members: Vec::new(), numel: 0 },
                ));
            }
            current.members.push(i);
            current.numel += numel;
        }
        if !current.members.is_empty() {
            buckets.push(current);
        }
    }
    buckets
}

/// The plan of a tensor list.
pub fn plan_tensors(tensors: &[Tensor], bucket_bytes: usize) -> Vec<Bucket> {
    let shapes: Vec<(Kind, Device, usize)> =
        tensors.iter().map(|t| (t.kind(), t.device(), t.numel())).collect();
    plan(&shapes, bucket_bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_split_by_kind_device_and_size() {
        let f = (Kind::Float, Device::Cpu);
        let list = [
            (f.0, f.1, 10),         // 40 bytes
            (Kind::Double, f.1, 3), // own kind
            (f.0, f.1, 20),         // 40 + 80 > 100: a new bucket
            (f.0, f.1, 0),          // empty: in no bucket
            (f.0, f.1, 5),          // 80 + 20 = 100: fits
            (f.0, f.1, 100),        // larger than a bucket: alone
        ];
        let b = plan(&list, 100);
        let members: Vec<(Kind, Vec<usize>, usize)> =
            b.iter().map(|b| (b.kind, b.members.clone(), b.numel)).collect();
        assert_eq!(
            members,
            [
                (Kind::Float, vec![0], 10),
                (Kind::Float, vec![2, 4], 25),
                (Kind::Float, vec![5], 100),
                (Kind::Double, vec![1], 3),
            ]
        );
    }
}

//! Observation memory shared by the engine and its worker processes.
//!
//! One anonymous memory file (`memfd`) holds a slot per environment; workers inherit its file
//! descriptor and write observations into their slots, the engine reads them in place. A restarted
//! worker maps the same file again, so nothing is re-allocated or re-sent after a fault.

use std::fs::File;
use std::os::fd::{AsRawFd, FromRawFd};

use anyhow::{bail, Context, Result};
use memmap2::MmapMut;

use crate::protocol::SlotLayout;

pub struct SharedObs {
    file: File,
    map: MmapMut,
    layout: SlotLayout,
    slots: usize,
}

impl SharedObs {
    /// Creates the memory for `slots` environments; its descriptor is inheritable by children.
    pub fn create(layout: SlotLayout, slots: usize) -> Result<Self> {
        let name = c"vla-rl-obs";
        // SAFETY: plain syscall; the returned descriptor is owned by `File` below.
        let fd = unsafe { libc::memfd_create(name.as_ptr(), 0) };
        if fd < 0 {
            bail!("memfd_create failed: {}", std::io::Error::last_os_error());
        }
        // SAFETY: `fd` is a fresh descriptor we own.
        let file = unsafe { File::from_raw_fd(fd) };
        file.set_len((layout.slot_bytes() * slots) as u64).context("sizing the observation memory")?;
        Self::map(file, layout, slots)
    }

    /// Maps a descriptor inherited from the engine (in a worker).
    ///
    /// # Safety
    /// `fd` must be the engine's observation memory, open in this process and not owned elsewhere.
    pub unsafe fn from_inherited_fd(fd: i32, layout: SlotLayout, slots: usize) -> Result<Self> {
        Self::map(File::from_raw_fd(fd), layout, slots)
    }

    fn map(file: File, layout: SlotLayout, slots: usize) -> Result<Self> {
        let expected = (layout.slot_bytes() * slots) as u64;
        let found = file.metadata()?.len();
        if found != expected {
            bail!("observation memory is {found} bytes, expected {expected}");
        }
        // SAFETY: the file is private to this engine and its workers; each slot has one writer
        // (its worker) and the engine reads a slot only between that worker's replies.
        let map = unsafe { MmapMut::map_mut(&file)? };
        Ok(Self { file, map, layout, slots })
    }

    pub fn raw_fd(&self) -> i32 {
        self.file.as_raw_fd()
    }

    pub fn layout(&self) -> SlotLayout {
        self.layout
    }

    fn region(&self, slot: usize, final_obs: bool) -> std::ops::Range<usize> {
        assert!(slot < self.slots, "slot {slot} out of range ({} slots)", self.slots);
        let start = slot * self.layout.slot_bytes() + usize::from(final_obs) * self.layout.obs_bytes();
        start..start + self.layout.obs_bytes()
    }

    /// The observation of `slot`: live, or the final one of its last finished episode.
    pub fn obs(&self, slot: usize, final_obs: bool) -> ObsRef<'_> {
        let bytes = &self.map[self.region(slot, final_obs)];
        let l = self.layout;
        let (image, wrist, proprio) = l.offsets();
        let wrist_len = if l.wrist_camera { l.image_len() } else { 0 };
        let proprio = &bytes[proprio..proprio + 4 * l.proprio_len];
        // SAFETY: the map is page-aligned and every part starts on a 64-byte boundary; any bit
        // pattern is a valid f32.
        let proprio = unsafe { std::slice::from_raw_parts(proprio.as_ptr() as *const f32, l.proprio_len) };
        ObsRef {
            image: &bytes[image..image + l.image_len()],
            wrist: &bytes[wrist..wrist + wrist_len],
            proprio,
        }
    }

    pub fn obs_mut(&mut self, slot: usize, final_obs: bool) -> ObsMut<'_> {
        let range = self.region(slot, final_obs);
        let l = self.layout;
        let (_, wrist_at, proprio_at) = l.offsets();
        let wrist_len = if l.wrist_camera { l.image_len() } else { 0 };
        let bytes = &mut self.map[range];
        let (image, rest) = bytes.split_at_mut(wrist_at);
        let (wrist, proprio) = rest.split_at_mut(proprio_at - wrist_at);
        ObsMut {
            image: &mut image[..l.image_len()],
            wrist: &mut wrist[..wrist_len],
            proprio: &mut proprio[..4 * l.proprio_len],
        }
    }

    /// Copies the live observation of `slot` over its final-observation region.
    pub fn save_final(&mut self, slot: usize) {
        let live = self.region(slot, false);
        let dst = self.region(slot, true).start;
        self.map.copy_within(live, dst);
    }
}

/// A view of one observation in shared memory.
pub struct ObsRef<'a> {
    /// uint8 [H, W, 3], row 0 at the top.
    pub image: &'a [u8],
    /// uint8 [H, W, 3], empty when the wrist camera is off.
    pub wrist: &'a [u8],
    pub proprio: &'a [f32],
}

pub struct ObsMut<'a> {
    pub image: &'a mut [u8],
    pub wrist: &'a mut [u8],
    /// f32 values as native-endian bytes.
    pub proprio: &'a mut [u8],
}

//! A TensorBoard event-file writer: scalars and images, nothing else.
//!
//! The format is TFRecord framing around `Event` protocol buffers; the three messages needed are
//! small enough to encode by hand, so errors stay ordinary `io::Error`s instead of panics in a
//! background thread (as in the `tensorboard-rs` crate). Field numbers are those of TensorFlow's
//! `event.proto` and `summary.proto`.
//!
//! A process that continues a run (a resumed SFT or RL, a rerun stage) writes a new event file
//! beside the earlier processes' files. The first time it writes a tag at step s, events of that
//! tag at steps ≥ s are removed from the earlier files: those steps were written by a process that
//! was killed after its last checkpoint and are being written again, and TensorBoard would show
//! them twice (its `SessionLog.START` purge is not honoured by every reader). The directory then
//! holds what one uninterrupted run would have written.

use std::collections::HashSet;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};

pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
    /// The earlier processes' event files in the same directory.
    earlier: Vec<PathBuf>,
    /// Tags this writer has written (their earlier events at later steps are gone).
    superseded: HashSet<String>,
}

impl EventWriter {
    /// Creates `logdir` and a new event file in it.
    pub fn create(logdir: &Path) -> Result<Self> {
        std::fs::create_dir_all(logdir).with_context(|| format!("creating {}", logdir.display()))?;
        let now = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
        let host = std::fs::read_to_string("/etc/hostname").unwrap_or_else(|_| "localhost".into());
        // A per-process counter after the pid (as torch's EventFileWriter): two writers of one
        // process within one second get two files, not one truncated by the other.
        static FILES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = FILES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let name =
            format!("events.out.tfevents.{}.{}.{}.{n}", now.as_secs(), host.trim(), std::process::id());
        let path = logdir.join(name);
        let mut earlier: Vec<PathBuf> = std::fs::read_dir(logdir)
            .with_context(|| format!("listing {}", logdir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("events.out.tfevents."))
            })
            .filter(|p| *p != path)
            .collect();
        earlier.sort();
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut writer = Self { path, out: BufWriter::new(file), earlier, superseded: HashSet::new() };
        let mut event = Vec::new();
        put_double(&mut event, 1, wall_time());
        put_bytes(&mut event, 3, b"brain.Event:2");
        writer.write_record(&event)?;
        writer.flush()?;
        Ok(writer)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn add_scalar(&mut self, tag: &str, value: f32, step: i64) -> Result<()> {
        self.supersede(tag, step)?;
        let mut v = Vec::new();
        put_bytes(&mut v, 1, tag.as_bytes());
        put_float(&mut v, 2, value);
        self.write_summary_value(&v, step)
    }

    /// An RGB image, uint8 [height, width, 3] row-major.
    pub fn add_image(&mut self, tag: &str, rgb: &[u8], height: u32, width: u32, step: i64) -> Result<()> {
        if rgb.len() != (height * width * 3) as usize {
            bail!("image {tag:?}: {} bytes for {height}x{width}x3", rgb.len());
        }
        self.supersede(tag, step)?;
        let mut encoded = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut encoded, width, height);
            encoder.set_color(png::ColorType::Rgb);
            encoder.set_depth(png::BitDepth::Eight);
            encoder.write_header()?.write_image_data(rgb)?;
        }
        let mut image = Vec::new();
        put_varint_field(&mut image, 1, height as u64);
        put_varint_field(&mut image, 2, width as u64);
        put_varint_field(&mut image, 3, 3);
        put_bytes(&mut image, 4, &encoded);
        let mut v = Vec::new();
        put_bytes(&mut v, 1, tag.as_bytes());
        put_bytes(&mut v, 4, &image);
        self.write_summary_value(&v, step)
    }

    /// On the first write of `tag`: drops the earlier files' events of `tag` at steps ≥ `step`.
    fn supersede(&mut self, tag: &str, step: i64) -> Result<()> {
        if self.earlier.is_empty() || self.superseded.contains(tag) {
            return Ok(());
        }
        self.superseded.insert(tag.to_string());
        for path in &self.earlier {
            // A file this cannot read (damaged, or not an event file) is left as it is: the run
            // goes on, its curves then show the earlier steps too.
            if let Err(e) = drop_events(path, |t, s| t == tag && s >= step) {
                eprintln!("warning: TensorBoard: {e:#}; left as it is");
            }
        }
        Ok(())
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out.flush().with_context(|| format!("writing {}", self.path.display()))
    }

    fn write_summary_value(&mut self, value: &[u8], step: i64) -> Result<()> {
        let mut summary = Vec::new();
        put_bytes(&mut summary, 1, value);
        let mut event = Vec::new();
        put_double(&mut event, 1, wall_time());
        put_varint_field(&mut event, 2, step as u64);
        put_bytes(&mut event, 5, &summary);
        self.write_record(&event)
    }

    /// TFRecord: length, masked CRC of the length, data, masked CRC of the data.
    fn write_record(&mut self, data: &[u8]) -> Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        let io = |e| anyhow::Error::new(e).context(format!("writing {}", self.path.display()));
        self.out.write_all(&len).map_err(io)?;
        self.out.write_all(&masked_crc32c(&len).to_le_bytes()).map_err(io)?;
        self.out.write_all(data).map_err(io)?;
        self.out.write_all(&masked_crc32c(data).to_le_bytes()).map_err(io)?;
        Ok(())
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

/// Rewrites the event file `path` without the events `drop(tag, step)` selects (any of their
/// summary values' tags); returns how many went. A record cut short at the end of the file (a
/// kill mid-write) is dropped; a damaged one before the end is an error, and the file is not
/// touched. The file is replaced whole (rename).
fn drop_events(path: &Path, mut drop: impl FnMut(&str, i64) -> bool) -> Result<usize> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (mut kept, mut dropped, mut at) = (Vec::with_capacity(bytes.len()), 0, 0);
    loop {
        let Some((record, next)) = read_record(&bytes, at) else {
            // A kill mid-write leaves less than a header, or an intact header announcing more
            // than the file holds: a cut tail. Anything else is damage.
            let rest = &bytes[at..];
            let cut = rest.len() < 12 || {
                let len = u64::from_le_bytes(rest[..8].try_into().unwrap());
                let header_ok =
                    masked_crc32c(&rest[..8]) == u32::from_le_bytes(rest[8..12].try_into().unwrap());
                header_ok && (rest.len() as u64) < len.saturating_add(16)
            };
            anyhow::ensure!(cut, "{}: a damaged record at byte {at}", path.display());
            break;
        };
        let (step, tags) = event_step_and_tags(record)
            .with_context(|| format!("{}: a malformed event at byte {at}", path.display()))?;
        if tags.iter().any(|t| drop(t, step)) {
            dropped += 1;
        } else {
            kept.extend_from_slice(&bytes[at..next]);
        }
        at = next;
    }
    if dropped > 0 || at < bytes.len() {
        let tmp = path.with_extension("rewrite");
        std::fs::write(&tmp, &kept).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("replacing {}", path.display()))?;
    }
    Ok(dropped)
}

/// The TFRecord at `at` (its data, and where the next begins), if whole and intact.
fn read_record(bytes: &[u8], at: usize) -> Option<(&[u8], usize)> {
    let header = bytes.get(at..at + 12)?;
    let len = u64::from_le_bytes(header[..8].try_into().ok()?);
    if masked_crc32c(&header[..8]) != u32::from_le_bytes(header[8..12].try_into().ok()?) {
        return None;
    }
    let end = (at + 12).checked_add(usize::try_from(len).ok()?)?;
    let data = bytes.get(at + 12..end)?;
    let crc = bytes.get(end..end + 4)?;
    (masked_crc32c(data) == u32::from_le_bytes(crc.try_into().ok()?)).then_some((data, end + 4))
}

/// An `Event`'s step and the tags of its summary values.
fn event_step_and_tags(event: &[u8]) -> Result<(i64, Vec<String>)> {
    let (mut step, mut tags) = (0, Vec::new());
    for (field, value) in fields(event)? {
        match (field, value) {
            (2, Field::Varint(v)) => step = v as i64,
            (5, Field::Bytes(summary)) => {
                for (f, v) in fields(summary)? {
                    if let (1, Field::Bytes(value)) = (f, v) {
                        for (f, v) in fields(value)? {
                            if let (1, Field::Bytes(tag)) = (f, v) {
                                tags.push(String::from_utf8_lossy(tag).into_owned());
                            }
                        }
                    }
                }
            }
            _ => {}
        }
    }
    Ok((step, tags))
}

enum Field<'a> {
    Varint(u64),
    Bytes(&'a [u8]),
    Fixed,
}

/// The (field number, value) pairs of a protocol buffer message.
fn fields(mut msg: &[u8]) -> Result<Vec<(u32, Field<'_>)>> {
    fn varint(msg: &mut &[u8]) -> Result<u64> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&b, rest) = msg.split_first().context("a varint runs past the message")?;
            *msg = rest;
            v |= u64::from(b & 0x7f) << shift;
            if b < 0x80 {
                return Ok(v);
            }
        }
        bail!("a varint longer than 10 bytes")
    }
    let mut out = Vec::new();
    while !msg.is_empty() {
        let key = varint(&mut msg)?;
        let field = (key >> 3) as u32;
        let value = match key & 7 {
            0 => Field::Varint(varint(&mut msg)?),
            1 | 5 => {
                let n = if key & 7 == 1 { 8 } else { 4 };
                anyhow::ensure!(msg.len() >= n, "a fixed-width field runs past the message");
                msg = &msg[n..];
                Field::Fixed
            }
            2 => {
                let n = usize::try_from(varint(&mut msg)?)?;
                anyhow::ensure!(msg.len() >= n, "a length-delimited field runs past the message");
                let (bytes, rest) = msg.split_at(n);
                msg = rest;
                Field::Bytes(bytes)
            }
            w => bail!("wire type {w}"),
        };
        out.push((field, value));
    }
    Ok(out)
}

fn wall_time() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_varint_field(out: &mut Vec<u8>, field: u32, v: u64) {
    put_varint(out, u64::from(field) << 3);
    put_varint(out, v);
}

fn put_double(out: &mut Vec<u8>, field: u32, v: f64) {
    put_varint(out, (u64::from(field) << 3) | 1);
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_float(out: &mut Vec<u8>, field: u32, v: f32) {
    put_varint(out, (u64::from(field) << 3) | 5);
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_bytes(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_varint(out, (u64::from(field) << 3) | 2);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// CRC-32C (Castagnoli), masked as TFRecord requires.
fn masked_crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { 0x82F6_3B78 ^ (c >> 1) } else { c >> 1 };
                k += 1;
            }
            table[i] = c;
            i += 1;
        }
        table
    };
    let mut crc = !0u32;
    for &b in data {
        crc = TABLE[((crc ^ u32::from(b)) & 0xFF) as usize] ^ (crc >> 8);
    }
    let crc = !crc;
    (crc.rotate_right(15)).wrapping_add(0xA282_EAD8)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steps_of(path: &Path, tag: &str) -> Vec<i64> {
        let bytes = std::fs::read(path).unwrap();
        let (mut out, mut at) = (Vec::new(), 0);
        while let Some((record, next)) = read_record(&bytes, at) {
            let (step, tags) = event_step_and_tags(record).unwrap();
            if tags.iter().any(|t| t == tag) {
                out.push(step);
            }
            at = next;
        }
        out
    }

    #[test]
    fn a_later_writer_supersedes_the_earlier_steps_of_the_tags_it_writes() {
        let dir = tempfile::tempdir().unwrap();
        let mut first = EventWriter::create(dir.path()).unwrap();
        for step in 0..10 {
            first.add_scalar("sft/loss", step as f32, step).unwrap();
            first.add_scalar("vision/loss", step as f32, step).unwrap();
        }
        first.add_image("eval_before/frames", &[0; 12], 2, 2, 0).unwrap();
        let old = first.path().to_path_buf();
        drop(first);
        // A kill mid-write leaves half a record at the end.
        let mut bytes = std::fs::read(&old).unwrap();
        bytes.extend_from_slice(&[9, 0, 0]);
        std::fs::write(&old, bytes).unwrap();
        let mut second = EventWriter::create(dir.path()).unwrap();
        second.add_scalar("sft/loss", 0.5, 6).unwrap();
        second.add_scalar("sft/loss", 0.5, 7).unwrap();
        second.flush().unwrap();
        assert_eq!(steps_of(&old, "sft/loss"), [0, 1, 2, 3, 4, 5]);
        assert_eq!(steps_of(&old, "vision/loss"), (0..10).collect::<Vec<_>>(), "other tags stay");
        assert_eq!(steps_of(&old, "eval_before/frames"), [0]);
        let bytes = std::fs::read(&old).unwrap();
        let mut at = 0;
        while let Some((_, next)) = read_record(&bytes, at) {
            at = next;
        }
        assert_eq!(at, bytes.len(), "the cut record is gone");
        assert_eq!(steps_of(second.path(), "sft/loss"), [6, 7]);
        // Only the first write of a tag supersedes: a later lower step drops nothing more.
        second.add_scalar("sft/loss", 0.5, 2).unwrap();
        assert_eq!(steps_of(&old, "sft/loss"), [0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn a_damaged_earlier_file_is_left_as_it_is_and_logging_goes_on() {
        let dir = tempfile::tempdir().unwrap();
        let mut first = EventWriter::create(dir.path()).unwrap();
        for step in 0..4 {
            first.add_scalar("sft/loss", 1.0, step).unwrap();
        }
        let old = first.path().to_path_buf();
        drop(first);
        // One flipped byte in the second record's data: damage, not a cut tail.
        let mut bytes = std::fs::read(&old).unwrap();
        let (_, second) = read_record(&bytes, 0).unwrap();
        bytes[second + 14] ^= 0xff;
        std::fs::write(&old, &bytes).unwrap();
        let err = format!("{:#}", drop_events(&old, |_, _| true).unwrap_err());
        assert!(err.contains("a damaged record at byte"), "{err}");
        let mut second_writer = EventWriter::create(dir.path()).unwrap();
        second_writer.add_scalar("sft/loss", 0.5, 0).unwrap();
        assert_eq!(std::fs::read(&old).unwrap(), bytes, "the damaged file was changed");
    }

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // CRC-32C("123456789") = 0xE3069283 (RFC 3720); unmask to compare.
        let masked = masked_crc32c(b"123456789");
        let crc = masked.wrapping_sub(0xA282_EAD8).rotate_left(15);
        assert_eq!(crc, 0xE306_9283);
    }
}

//! The bounds on what an input may make a node allocate or run — voxels, bytes, text, steps —
//! each with the environment variable that raises it. Every reader checks its bound *before* it
//! allocates (from a header's sizes, or by reading at most one byte past the bound), so a hostile
//! file is a clear error naming the bound, never an out-of-memory kill or a hang.

use std::io::Read;
use std::path::Path;

/// One bound: its default and the variable that overrides it.
#[derive(Clone, Copy, Debug)]
pub struct Limit {
    /// What is bounded, for messages (`"voxels"`, `"bytes"` …).
    pub unit: &'static str,
    /// What the bound is for, for messages.
    pub what: &'static str,
    pub env: &'static str,
    pub default: u64,
}

/// Fine voxels of a volume: 2²⁸ (a 640³ grid; the 1 mm MNI152 brain is 7.2 M).
pub const VOXELS: Limit = Limit {
    unit: "voxels",
    what: "the volume memory guard",
    env: "INCISE_MAX_VOXELS",
    default: 1 << 28,
};
/// Bytes of a volume file, compressed on disk and decompressed: 1 GiB (the 1 mm MNI152 brain in
/// f64 is 58 MB). Peak memory of a volume read is about this plus 12 bytes per voxel.
pub const VOLUME_BYTES: Limit = Limit {
    unit: "bytes",
    what: "the volume byte bound",
    env: "INCISE_MAX_VOLUME_BYTES",
    default: 1 << 30,
};
/// Bytes of a text input (scene TOML, tool path, launch graph, device profile): 64 MiB (a
/// 1 kHz tool path of an hour is about 200 MB in this format: split it or raise the bound).
pub const TEXT_BYTES: Limit = Limit {
    unit: "bytes",
    what: "the text input bound",
    env: "INCISE_MAX_TEXT_BYTES",
    default: 64 << 20,
};
/// Simulation steps one command may run: 10⁷ (2.8 h of simulated time at dt = 1 ms).
pub const STEPS: Limit = Limit {
    unit: "steps",
    what: "the step count bound",
    env: "INCISE_MAX_STEPS",
    default: 10_000_000,
};

impl Limit {
    /// The bound in force: the variable's value where it is a number, else the default.
    pub fn get(&self) -> u64 {
        std::env::var(self.env)
            .ok()
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(self.default)
    }

    /// `Err(message)` when `value` is over the bound: the value, the bound and how to raise it.
    pub fn check(&self, value: u64) -> Result<(), String> {
        let max = self.get();
        if value <= max {
            return Ok(());
        }
        Err(format!(
            "{value} {unit} is more than {max} {unit} ({what}; set {env} to raise it)",
            unit = self.unit,
            what = self.what,
            env = self.env
        ))
    }
}

/// A whole file, at most `limit` bytes of it: more is an error naming the bound (`/dev/zero` or
/// a runaway file stops at the bound plus one byte).
pub fn read_bounded(path: &Path, limit: Limit) -> std::io::Result<Vec<u8>> {
    let max = limit.get();
    let mut buf = Vec::new();
    std::fs::File::open(path)?
        .take(max.saturating_add(1))
        .read_to_end(&mut buf)?;
    limit
        .check(buf.len() as u64)
        .map_err(|e| std::io::Error::other(format!("larger than the bound: {e}")))?;
    Ok(buf)
}

/// A whole text file within [`TEXT_BYTES`], as UTF-8.
pub fn read_text(path: &Path) -> std::io::Result<String> {
    String::from_utf8(read_bounded(path, TEXT_BYTES)?).map_err(|_| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            "stream did not contain valid UTF-8",
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_past_the_bound_stops_there() {
        let dir = std::env::temp_dir().join(format!("incise-limits-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let small = Limit {
            unit: "bytes",
            what: "a test bound",
            env: "INCISE_TEST_NO_SUCH_VAR",
            default: 10,
        };
        let f = dir.join("eleven");
        std::fs::write(&f, b"01234567890").unwrap();
        let e = read_bounded(&f, small).unwrap_err().to_string();
        assert_eq!(
            e,
            "larger than the bound: 11 bytes is more than 10 bytes (a test bound; set \
             INCISE_TEST_NO_SUCH_VAR to raise it)"
        );
        std::fs::write(&f, b"0123456789").unwrap();
        assert_eq!(read_bounded(&f, small).unwrap().len(), 10);
        // an endless source ends at the bound
        let e = read_bounded(Path::new("/dev/zero"), small).unwrap_err();
        assert!(e.to_string().contains("11 bytes"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

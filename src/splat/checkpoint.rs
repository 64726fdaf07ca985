//! Training checkpoints: parameter rows, Adam moments and the iteration reached, in one
//! little-endian binary file `checkpoint.bin` inside the configured directory, written to a
//! temporary name and renamed so a crash never leaves a half-written checkpoint.
//!
//! Layout: magic `GGSPLAT1`, u32 version (1), u32 iteration, u32 feature_dim, u32 reserved,
//! u64 Gaussian count n, then n·stride f32 rows, n·stride f32 Adam m, n·stride f32 Adam v.
//! Invariant: a loaded checkpoint has exactly the lengths its header promises.

use std::path::{Path, PathBuf};

use super::SplatError;
use super::layout::stride;

const MAGIC: &[u8; 8] = b"GGSPLAT1";
const VERSION: u32 = 1;
const HEADER: usize = 8 + 4 * 4 + 8;

/// What a checkpoint holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub iteration: u32,
    pub feature_dim: usize,
    pub rows: Vec<f32>,
    pub adam_m: Vec<f32>,
    pub adam_v: Vec<f32>,
}

/// The checkpoint file inside `dir`.
pub fn path_in(dir: &Path) -> PathBuf {
    dir.join("checkpoint.bin")
}

fn io(file: &Path) -> impl Fn(std::io::Error) -> SplatError + '_ {
    move |source| SplatError::Io {
        file: file.display().to_string(),
        source,
    }
}

/// Write `ck` into `dir` atomically.
pub fn save(dir: &Path, ck: &Checkpoint) -> Result<PathBuf, SplatError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let n = ck.rows.len() / stride(ck.feature_dim);
    let mut bytes = Vec::with_capacity(HEADER + 12 * ck.rows.len());
    bytes.extend_from_slice(MAGIC);
    for v in [VERSION, ck.iteration, ck.feature_dim as u32, 0] {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    bytes.extend_from_slice(&(n as u64).to_le_bytes());
    for arr in [&ck.rows, &ck.adam_m, &ck.adam_v] {
        for v in arr.iter() {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    let final_path = path_in(dir);
    let tmp = dir.join("checkpoint.bin.tmp");
    std::fs::write(&tmp, &bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &final_path).map_err(io(&final_path))?;
    Ok(final_path)
}

/// Parse checkpoint bytes; `file` names the source in errors.
pub fn parse(bytes: &[u8], file: &str) -> Result<Checkpoint, SplatError> {
    let bad = |m: String| SplatError::Checkpoint {
        file: file.to_string(),
        message: m,
    };
    if bytes.len() < HEADER {
        return Err(bad(format!(
            "{} bytes is shorter than the {HEADER}-byte header",
            bytes.len()
        )));
    }
    if &bytes[..8] != MAGIC {
        return Err(bad(
            "bad magic at byte 0 (not a gaussiangraph splat checkpoint)".into(),
        ));
    }
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"));
    let version = u32_at(8);
    if version != VERSION {
        return Err(bad(format!(
            "byte 8: version {version}, expected {VERSION}"
        )));
    }
    let iteration = u32_at(12);
    let feature_dim = u32_at(16) as usize;
    if feature_dim > super::layout::MAX_FEATURES {
        return Err(bad(format!(
            "byte 16: feature_dim {feature_dim} exceeds 16"
        )));
    }
    let n = u64::from_le_bytes(bytes[24..32].try_into().expect("8 bytes"));
    let per = stride(feature_dim) as u64;
    let expected = (HEADER as u64).checked_add(
        n.checked_mul(per * 12)
            .ok_or_else(|| bad(format!("byte 24: count {n} overflows")))?,
    );
    if expected != Some(bytes.len() as u64) {
        return Err(bad(format!(
            "byte 24: {n} Gaussians need {} bytes, file has {}",
            expected
                .map(|e| e.to_string())
                .unwrap_or_else(|| "too many".into()),
            bytes.len()
        )));
    }
    let len = (n * per) as usize;
    let floats = |k: usize| -> Vec<f32> {
        let start = HEADER + k * len * 4;
        bytes[start..start + len * 4]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect()
    };
    Ok(Checkpoint {
        iteration,
        feature_dim,
        rows: floats(0),
        adam_m: floats(1),
        adam_v: floats(2),
    })
}

/// Load the checkpoint in `dir`, `None` when there is none.
pub fn load(dir: &Path) -> Result<Option<Checkpoint>, SplatError> {
    let p = path_in(dir);
    match std::fs::read(&p) {
        Ok(bytes) => parse(&bytes, &p.display().to_string()).map(Some),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&p)(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Checkpoint {
        let p = stride(2);
        Checkpoint {
            iteration: 1234,
            feature_dim: 2,
            rows: (0..3 * p).map(|i| i as f32 * 0.5).collect(),
            adam_m: (0..3 * p).map(|i| -(i as f32)).collect(),
            adam_v: (0..3 * p).map(|i| i as f32 * 2.0).collect(),
        }
    }

    #[test]
    fn checkpoint_round_trip_is_identical() {
        let dir = tempfile::tempdir().unwrap();
        let ck = sample();
        save(dir.path(), &ck).unwrap();
        assert_eq!(load(dir.path()).unwrap(), Some(ck));
        assert!(!dir.path().join("checkpoint.bin.tmp").exists());
    }

    #[test]
    fn checkpoint_missing_is_none() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(load(dir.path()).unwrap(), None);
    }

    #[test]
    fn checkpoint_malformed_inputs_are_rejected_with_location() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), &sample()).unwrap();
        let good = std::fs::read(path_in(dir.path())).unwrap();
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (good[..10].to_vec(), "header"),
            (
                {
                    let mut b = good.clone();
                    b[0] = b'X';
                    b
                },
                "magic",
            ),
            (
                {
                    let mut b = good.clone();
                    b[8] = 9;
                    b
                },
                "version",
            ),
            (
                {
                    let mut b = good.clone();
                    b[16] = 40;
                    b
                },
                "feature_dim",
            ),
            (good[..good.len() - 4].to_vec(), "byte 24"),
            (
                {
                    let mut b = good.clone();
                    b[24..32].copy_from_slice(&u64::MAX.to_le_bytes());
                    b
                },
                "byte 24",
            ),
        ];
        for (bytes, want) in cases {
            let err = parse(&bytes, "ck.bin").unwrap_err().to_string();
            assert!(
                err.contains(want) && err.contains("ck.bin"),
                "{err} should mention {want}"
            );
        }
    }
}

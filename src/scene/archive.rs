//! Safe extraction of uploaded archives (`.zip`, `.tar`, `.tar.gz`) into a folder.
//!
//! Invariants: nothing is written outside `dest` — entries with absolute paths, drive letters,
//! `..` components, NUL bytes or non-UTF-8 names are refused, and so are symlinks, hard links and
//! device or fifo entries; no file is overwritten (a duplicate entry is an error); the number of
//! entries and the *decompressed* bytes actually written are counted against
//! [`ArchiveLimits`] while extracting (declared sizes are never trusted, which defeats zip
//! bombs); an archive without any file is refused. When every entry sits under one top-level
//! folder, that folder is stripped. macOS resource forks (`__MACOSX/`, `._*`) are skipped. On
//! error `dest` is left empty.

use std::io::{Read, Seek};
use std::path::{Path, PathBuf};

use super::types::SceneError;

/// The archive formats we extract.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArchiveKind {
    Zip,
    Tar,
    TarGz,
}

/// Bounds on what one archive may unpack to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArchiveLimits {
    /// Entries of any kind (files and folders).
    pub max_entries: usize,
    /// Sum of the decompressed sizes of all files.
    pub max_total_bytes: u64,
}

impl Default for ArchiveLimits {
    fn default() -> Self {
        ArchiveLimits {
            max_entries: 100_000,
            max_total_bytes: 32 << 30,
        }
    }
}

/// Name used for the archive itself in errors.
const ARCHIVE: &str = "<archive>";

/// Longest entry path accepted, in bytes.
const MAX_PATH: usize = 4096;

/// Guess the archive kind from its first bytes: zip local/end headers, gzip magic (taken as a
/// gzipped tar), the POSIX/GNU `ustar` magic, or a v7 tar header with a valid checksum (or the
/// two zero blocks of an empty tar).
pub fn detect_archive(bytes: &[u8]) -> Option<ArchiveKind> {
    if bytes.starts_with(b"PK\x03\x04")
        || bytes.starts_with(b"PK\x05\x06")
        || bytes.starts_with(b"PK\x07\x08")
    {
        return Some(ArchiveKind::Zip);
    }
    if bytes.starts_with(&[0x1f, 0x8b]) {
        return Some(ArchiveKind::TarGz);
    }
    if bytes.len() >= 262 && &bytes[257..262] == b"ustar" {
        return Some(ArchiveKind::Tar);
    }
    if bytes.len() >= 512 {
        let h = &bytes[..512];
        if h.iter().all(|&b| b == 0) {
            return (bytes.len() >= 1024 && bytes[512..1024].iter().all(|&b| b == 0))
                .then_some(ArchiveKind::Tar);
        }
        let stored = std::str::from_utf8(&h[148..156])
            .ok()
            .map(|s| s.trim_matches(|c: char| c == '\0' || c == ' '))
            .and_then(|s| u32::from_str_radix(s, 8).ok());
        let sum: u32 = h
            .iter()
            .enumerate()
            .map(|(i, &b)| {
                if (148..156).contains(&i) {
                    32
                } else {
                    b as u32
                }
            })
            .sum();
        if stored == Some(sum) {
            return Some(ArchiveKind::Tar);
        }
    }
    None
}

/// Validate an entry name and split it into components. `Ok(None)`: skip the entry.
fn entry_components(raw: &[u8], index: usize) -> Result<Option<Vec<String>>, SceneError> {
    let shown = String::from_utf8_lossy(raw).into_owned();
    let bad = |msg: &str| {
        SceneError::malformed(&shown, format!("archive entry {index}"), msg.to_string())
    };
    if raw.len() > MAX_PATH {
        return Err(bad("path too long"));
    }
    if raw.contains(&0) {
        return Err(bad("path contains a NUL byte"));
    }
    let name = std::str::from_utf8(raw).map_err(|_| bad("path is not valid UTF-8"))?;
    if name.starts_with('/') || name.starts_with('\\') || name.get(1..2) == Some(":") {
        return Err(bad("absolute path refused"));
    }
    let mut parts = Vec::new();
    for c in name.split(['/', '\\']) {
        match c {
            "" | "." => {}
            ".." => {
                return Err(bad(
                    "path with '..' refused (it could leave the extraction folder)",
                ));
            }
            c => parts.push(c.to_string()),
        }
    }
    if parts.is_empty() {
        return Ok(None);
    }
    if parts[0] == "__MACOSX" || parts.last().is_some_and(|p| p.starts_with("._")) {
        return Ok(None);
    }
    Ok(Some(parts))
}

/// Whether an I/O error means "a file of the archive is in the way of another" (the archive's
/// fault) rather than a failure of our disk.
fn is_conflict(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    matches!(e.kind(), AlreadyExists | NotADirectory | IsADirectory)
}

/// `create_dir_all` for an entry's folders; a file already standing where a folder must go is
/// the archive's conflict, not an I/O failure.
fn make_dirs(p: &Path, shown: &str, index: usize) -> Result<(), SceneError> {
    std::fs::create_dir_all(p).map_err(|e| {
        if is_conflict(&e) {
            SceneError::malformed(
                shown,
                format!("archive entry {index}"),
                "conflicts with a file of the same name",
            )
        } else {
            SceneError::Io {
                file: p.display().to_string(),
                source: e,
            }
        }
    })
}

struct Extractor<'a> {
    dest: &'a Path,
    limits: &'a ArchiveLimits,
    entries: usize,
    total: u64,
    files: Vec<Vec<String>>,
    dirs: Vec<Vec<String>>,
}

impl Extractor<'_> {
    fn count_entry(&mut self, shown: &str, index: usize) -> Result<(), SceneError> {
        self.entries += 1;
        if self.entries > self.limits.max_entries {
            return Err(SceneError::Invalid {
                file: ARCHIVE.into(),
                message: format!(
                    "more than {} entries (limit reached at entry {index} '{shown}')",
                    self.limits.max_entries
                ),
            });
        }
        Ok(())
    }

    fn add_dir(&mut self, parts: Vec<String>, index: usize) -> Result<(), SceneError> {
        let shown = parts.join("/");
        let p = self.dest.join(&shown);
        make_dirs(&p, &shown, index)?;
        self.dirs.push(parts);
        Ok(())
    }

    fn add_file(
        &mut self,
        parts: Vec<String>,
        index: usize,
        data: &mut dyn Read,
    ) -> Result<(), SceneError> {
        let shown = parts.join("/");
        let path = self.dest.join(&shown);
        let io = |source| SceneError::Io {
            file: path.display().to_string(),
            source,
        };
        if let Some(parent) = path.parent() {
            make_dirs(parent, &shown, index)?;
        }
        let mut f = match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
        {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(SceneError::malformed(
                    &shown,
                    format!("archive entry {index}"),
                    "duplicate entry (or a file and a folder of the same name)",
                ));
            }
            Err(e) if is_conflict(&e) => {
                return Err(SceneError::malformed(
                    &shown,
                    format!("archive entry {index}"),
                    "conflicts with a folder of the same name",
                ));
            }
            Err(e) => return Err(io(e)),
        };
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            let n = match data.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => {
                    return Err(SceneError::malformed(
                        &shown,
                        format!("archive entry {index}"),
                        format!("corrupt entry data: {e}"),
                    ));
                }
            };
            self.total += n as u64;
            if self.total > self.limits.max_total_bytes {
                return Err(SceneError::Invalid {
                    file: ARCHIVE.into(),
                    message: format!(
                        "decompressed content exceeds the limit of {} bytes (reached in entry {index} '{shown}')",
                        self.limits.max_total_bytes
                    ),
                });
            }
            std::io::Write::write_all(&mut f, &buf[..n]).map_err(io)?;
        }
        self.files.push(parts);
        Ok(())
    }
}

fn extract_zip<R: Read + Seek>(reader: R, ex: &mut Extractor<'_>) -> Result<(), SceneError> {
    let mut zip = zip::ZipArchive::new(reader).map_err(|e| {
        SceneError::malformed(
            ARCHIVE,
            "zip central directory",
            format!("not a readable zip archive: {e}"),
        )
    })?;
    if zip.len() > ex.limits.max_entries {
        return Err(SceneError::Invalid {
            file: ARCHIVE.into(),
            message: format!(
                "{} entries, more than the limit of {}",
                zip.len(),
                ex.limits.max_entries
            ),
        });
    }
    for i in 0..zip.len() {
        let mut f = zip.by_index(i).map_err(|e| {
            SceneError::malformed(
                ARCHIVE,
                format!("archive entry {i}"),
                format!("cannot read entry: {e}"),
            )
        })?;
        let raw = f.name_raw().to_vec();
        let shown = String::from_utf8_lossy(&raw).into_owned();
        ex.count_entry(&shown, i)?;
        let Some(parts) = entry_components(&raw, i)? else {
            continue;
        };
        if f.is_symlink() {
            return Err(SceneError::malformed(
                &shown,
                format!("archive entry {i}"),
                "symbolic links are refused",
            ));
        }
        if f.is_dir() {
            ex.add_dir(parts, i)?;
        } else {
            ex.add_file(parts, i, &mut f)?;
        }
    }
    Ok(())
}

fn extract_tar<R: Read>(reader: R, ex: &mut Extractor<'_>) -> Result<(), SceneError> {
    let mut ar = tar::Archive::new(reader);
    let entries = ar.entries().map_err(|e| {
        SceneError::malformed(
            ARCHIVE,
            "tar header",
            format!("not a readable tar archive: {e}"),
        )
    })?;
    for (i, entry) in entries.enumerate() {
        let mut entry = entry.map_err(|e| {
            SceneError::malformed(
                ARCHIVE,
                format!("archive entry {i}"),
                format!("corrupt tar entry: {e}"),
            )
        })?;
        let raw = entry.path_bytes().into_owned();
        let shown = String::from_utf8_lossy(&raw).into_owned();
        let ty = entry.header().entry_type();
        if ty.is_pax_global_extensions() {
            continue;
        }
        ex.count_entry(&shown, i)?;
        let Some(parts) = entry_components(&raw, i)? else {
            continue;
        };
        let loc = format!("archive entry {i}");
        if ty.is_symlink() {
            return Err(SceneError::malformed(
                &shown,
                loc,
                "symbolic links are refused",
            ));
        }
        if ty.is_hard_link() {
            return Err(SceneError::malformed(&shown, loc, "hard links are refused"));
        }
        if ty.is_dir() {
            ex.add_dir(parts, i)?;
        } else if ty.is_file() || ty.is_contiguous() {
            ex.add_file(parts, i, &mut entry)?;
        } else {
            return Err(SceneError::malformed(
                &shown,
                loc,
                format!("entry type {:?} is refused (only files and folders)", ty),
            ));
        }
    }
    Ok(())
}

/// If every entry sits under one top-level folder, move its contents up into `dest`.
fn strip_single_root(
    dest: &Path,
    files: &mut [Vec<String>],
    dirs: &[Vec<String>],
) -> Result<(), SceneError> {
    let Some(top) = files.first().map(|f| f[0].clone()) else {
        return Ok(());
    };
    let all_under =
        files.iter().all(|f| f.len() >= 2 && f[0] == top) && dirs.iter().all(|d| d[0] == top);
    if !all_under {
        return Ok(());
    }
    let io = |p: &Path| {
        let file = p.display().to_string();
        move |source| SceneError::Io { file, source }
    };
    // Rename the root away first so a child with the same name as the root cannot clash.
    let tmp = dest.join(format!(".strip-{}", uuid::Uuid::new_v4()));
    std::fs::rename(dest.join(&top), &tmp).map_err(io(&tmp))?;
    for child in std::fs::read_dir(&tmp).map_err(io(&tmp))? {
        let child = child.map_err(io(&tmp))?;
        let to = dest.join(child.file_name());
        std::fs::rename(child.path(), &to).map_err(io(&to))?;
    }
    std::fs::remove_dir(&tmp).map_err(io(&tmp))?;
    for f in files.iter_mut() {
        f.remove(0);
    }
    Ok(())
}

/// Extract `reader` (an archive of `kind`) into `dest`, which must be empty or not exist yet.
/// Returns the extracted files relative to `dest`, sorted.
pub fn extract_archive<R: Read + Seek>(
    reader: R,
    kind: ArchiveKind,
    dest: &Path,
    limits: &ArchiveLimits,
) -> Result<Vec<PathBuf>, SceneError> {
    let dest_io = |source| SceneError::Io {
        file: dest.display().to_string(),
        source,
    };
    std::fs::create_dir_all(dest).map_err(dest_io)?;
    if std::fs::read_dir(dest).map_err(dest_io)?.next().is_some() {
        return Err(dest_io(std::io::Error::new(
            std::io::ErrorKind::AlreadyExists,
            "extraction folder is not empty",
        )));
    }
    let mut ex = Extractor {
        dest,
        limits,
        entries: 0,
        total: 0,
        files: Vec::new(),
        dirs: Vec::new(),
    };
    let result = match kind {
        ArchiveKind::Zip => extract_zip(reader, &mut ex),
        ArchiveKind::Tar => extract_tar(reader, &mut ex),
        ArchiveKind::TarGz => extract_tar(flate2::read::MultiGzDecoder::new(reader), &mut ex),
    }
    .and_then(|()| {
        if ex.files.is_empty() {
            Err(SceneError::Invalid {
                file: ARCHIVE.into(),
                message: "archive holds no files".into(),
            })
        } else {
            strip_single_root(dest, &mut ex.files, &ex.dirs)
        }
    });
    if let Err(e) = result {
        clear_dir(dest);
        return Err(e);
    }
    let mut out: Vec<PathBuf> = ex
        .files
        .iter()
        .map(|f| PathBuf::from(f.join("/")))
        .collect();
    out.sort();
    Ok(out)
}

/// Best-effort removal of everything inside `dir` (after a failed extraction).
fn clear_dir(dir: &Path) {
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            let _ = if p.is_dir() && !p.is_symlink() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Cursor, Write};
    use zip::write::SimpleFileOptions;

    fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let opts =
            SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
        for (name, data) in entries {
            if name.ends_with('/') {
                w.add_directory(*name, opts).unwrap();
            } else {
                w.start_file(*name, opts).unwrap();
                w.write_all(data).unwrap();
            }
        }
        w.finish().unwrap().into_inner()
    }

    /// A tar built by hand so that hostile names (which the `tar` builder refuses) can be made.
    fn tar_of(entries: &[(&str, u8, &[u8])]) -> Vec<u8> {
        let mut out = Vec::new();
        for (name, ty, data) in entries {
            let mut h = tar::Header::new_ustar();
            h.as_mut_bytes()[..name.len()].copy_from_slice(name.as_bytes());
            h.set_size(data.len() as u64);
            h.set_entry_type(tar::EntryType::new(*ty));
            h.set_mode(0o644);
            if *ty == b'2' || *ty == b'1' {
                h.set_link_name("target").unwrap();
            }
            h.set_cksum();
            out.extend_from_slice(h.as_bytes());
            out.extend_from_slice(data);
            out.resize(out.len().div_ceil(512) * 512, 0);
        }
        out.resize(out.len() + 1024, 0);
        out
    }

    fn gz(data: &[u8]) -> Vec<u8> {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        e.write_all(data).unwrap();
        e.finish().unwrap()
    }

    fn extract(
        bytes: &[u8],
        kind: ArchiveKind,
        limits: ArchiveLimits,
    ) -> (tempfile::TempDir, Result<Vec<PathBuf>, SceneError>) {
        let dir = tempfile::tempdir().unwrap();
        let r = extract_archive(
            Cursor::new(bytes.to_vec()),
            kind,
            &dir.path().join("out"),
            &limits,
        );
        (dir, r)
    }

    #[test]
    fn every_kind_extracts_and_strips_single_top_folder() {
        let files: [(&str, &[u8]); 3] = [
            ("scene/images/a.jpg", b"AAA"),
            ("scene/transforms.json", b"{}"),
            ("scene/sparse/0/cameras.txt", b"# x"),
        ];
        let z = zip_of(&files);
        let t = tar_of(&files.map(|(n, d)| (n, b'0', d)));
        for (bytes, kind) in [
            (z, ArchiveKind::Zip),
            (t.clone(), ArchiveKind::Tar),
            (gz(&t), ArchiveKind::TarGz),
        ] {
            assert_eq!(detect_archive(&bytes), Some(kind));
            let (dir, r) = extract(&bytes, kind, ArchiveLimits::default());
            let got = r.unwrap();
            let want: Vec<PathBuf> = ["images/a.jpg", "sparse/0/cameras.txt", "transforms.json"]
                .iter()
                .map(PathBuf::from)
                .collect();
            assert_eq!(got, want, "{kind:?}");
            assert_eq!(
                std::fs::read(dir.path().join("out/images/a.jpg")).unwrap(),
                b"AAA"
            );
            assert!(!dir.path().join("out/scene").exists());
        }
    }

    #[test]
    fn two_top_folders_are_kept_and_macos_forks_skipped() {
        let z = zip_of(&[
            ("a/x.txt", b"1"),
            ("b/y.txt", b"2"),
            ("__MACOSX/a/._x.txt", b"junk"),
        ]);
        let (_d, r) = extract(&z, ArchiveKind::Zip, ArchiveLimits::default());
        assert_eq!(
            r.unwrap(),
            vec![PathBuf::from("a/x.txt"), PathBuf::from("b/y.txt")]
        );
        // A root folder containing a child of the same name.
        let z = zip_of(&[("fox/fox/x.txt", b"1"), ("fox/y.txt", b"2")]);
        let (d, r) = extract(&z, ArchiveKind::Zip, ArchiveLimits::default());
        assert_eq!(
            r.unwrap(),
            vec![PathBuf::from("fox/x.txt"), PathBuf::from("y.txt")]
        );
        assert!(d.path().join("out/fox/x.txt").is_file());
    }

    #[test]
    fn hostile_entries_are_refused_and_dest_left_empty() {
        let cases: Vec<(Vec<u8>, ArchiveKind, &str)> = vec![
            (
                zip_of(&[("ok.txt", b"1"), ("../evil.txt", b"x")]),
                ArchiveKind::Zip,
                "'..'",
            ),
            (zip_of(&[("/etc/evil", b"x")]), ArchiveKind::Zip, "absolute"),
            (
                zip_of(&[("a\\..\\..\\evil", b"x")]),
                ArchiveKind::Zip,
                "'..'",
            ),
            (
                tar_of(&[("../../evil", b'0', b"x")]),
                ArchiveKind::Tar,
                "'..'",
            ),
            (
                tar_of(&[("/abs", b'0', b"x")]),
                ArchiveKind::Tar,
                "absolute",
            ),
            (
                tar_of(&[("ok", b'0', b"1"), ("link", b'2', b"")]),
                ArchiveKind::Tar,
                "symbolic links",
            ),
            (
                tar_of(&[("hard", b'1', b"")]),
                ArchiveKind::Tar,
                "hard links",
            ),
            (tar_of(&[("fifo", b'6', b"")]), ArchiveKind::Tar, "refused"),
            (
                tar_of(&[("a", b'0', b"1"), ("a/b", b'0', b"2")]),
                ArchiveKind::Tar,
                "conflicts with a file",
            ),
            (
                tar_of(&[("a", b'0', b"1"), ("a/", b'5', b"")]),
                ArchiveKind::Tar,
                "conflicts with a file",
            ),
            (
                tar_of(&[("a/", b'5', b""), ("a", b'0', b"1")]),
                ArchiveKind::Tar,
                "folder of the same name",
            ),
            (
                tar_of(&[("a", b'0', b"1"), ("a", b'0', b"2")]),
                ArchiveKind::Tar,
                "duplicate",
            ),
            (zip_of(&[]), ArchiveKind::Zip, "no files"),
            (zip_of(&[("dir/", b"")]), ArchiveKind::Zip, "no files"),
            (tar_of(&[]), ArchiveKind::Tar, "no files"),
            (
                b"PK\x03\x04garbage".to_vec(),
                ArchiveKind::Zip,
                "not a readable zip",
            ),
            (vec![0x1f, 0x8b, 1, 2, 3], ArchiveKind::TarGz, "archive"),
        ];
        for (bytes, kind, want) in cases {
            let (d, r) = extract(&bytes, kind, ArchiveLimits::default());
            let e = r.unwrap_err();
            assert!(e.is_user_error(), "{e}");
            assert!(e.to_string().contains(want), "{e} lacks {want}");
            assert_eq!(
                std::fs::read_dir(d.path().join("out")).unwrap().count(),
                0,
                "{e}"
            );
            assert!(!d.path().join("evil.txt").exists());
        }
    }

    #[test]
    fn zip_symlinks_are_refused() {
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        w.add_symlink("link", "/etc/passwd", SimpleFileOptions::default())
            .unwrap();
        let z = w.finish().unwrap().into_inner();
        let (_d, r) = extract(&z, ArchiveKind::Zip, ArchiveLimits::default());
        assert!(r.unwrap_err().to_string().contains("symbolic links"));
    }

    #[test]
    fn limits_count_real_decompressed_bytes_and_entries() {
        // 8 MiB of zeros deflates to a few KiB: a small bomb.
        let big = vec![0u8; 8 << 20];
        let z = zip_of(&[("bomb.bin", &big)]);
        assert!(z.len() < 100_000);
        let lim = ArchiveLimits {
            max_entries: 10,
            max_total_bytes: 1 << 20,
        };
        let (_d, r) = extract(&z, ArchiveKind::Zip, lim);
        assert!(r.unwrap_err().to_string().contains("exceeds the limit"));
        let (_d, r) = extract(
            &gz(&tar_of(&[("bomb.bin", b'0', &big)])),
            ArchiveKind::TarGz,
            lim,
        );
        assert!(r.unwrap_err().to_string().contains("exceeds the limit"));
        let many: Vec<(String, Vec<u8>)> = (0..11).map(|i| (format!("f{i}"), vec![1u8])).collect();
        let refs: Vec<(&str, &[u8])> = many
            .iter()
            .map(|(n, d)| (n.as_str(), d.as_slice()))
            .collect();
        let (_d, r) = extract(&zip_of(&refs), ArchiveKind::Zip, lim);
        assert!(r.unwrap_err().to_string().contains("limit of 10"));
        let t: Vec<(&str, u8, &[u8])> = refs.iter().map(|(n, d)| (*n, b'0', *d)).collect();
        let (_d, r) = extract(&tar_of(&t), ArchiveKind::Tar, lim);
        assert!(r.unwrap_err().to_string().contains("more than 10 entries"));
        let (_d, r) = extract(&tar_of(&t[..10]), ArchiveKind::Tar, lim);
        assert_eq!(r.unwrap().len(), 10);
    }

    #[test]
    fn detect_archive_recognises_magic_and_rejects_other_bytes() {
        assert_eq!(detect_archive(b"PK\x05\x06"), Some(ArchiveKind::Zip));
        assert_eq!(detect_archive(&[0u8; 1024]), Some(ArchiveKind::Tar));
        assert_eq!(detect_archive(&[0u8; 600]), None);
        assert_eq!(detect_archive(b"ply\nformat"), None);
        assert_eq!(detect_archive(&[7u8; 2000]), None);
        // A v7 header (no ustar magic) with a valid checksum.
        let mut t = tar_of(&[("a", b'0', b"x")]);
        t[257..265].fill(0);
        let mut h = tar::Header::from_byte_slice(&t[..512]).clone();
        h.set_cksum();
        t[..512].copy_from_slice(h.as_bytes());
        assert_eq!(detect_archive(&t), Some(ArchiveKind::Tar));
    }
}

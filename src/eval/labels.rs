//! Point-level label PLYs, the ground truth of the 3D point protocol: ScanNet's
//! `*_vh_clean_2.labels.ply` (`x y z red green blue alpha label`), Replica / OpenGaussian
//! exports, and our own `gt_points.ply` (`… label instance`). ASCII and binary (little or big
//! endian) bodies are read; the vertex element must come first, later elements are ignored.
//!
//! The semantic label is the first vertex property named `label`, `semantic`, `class`,
//! `category_id` or `semantic_id`; the instance id (optional) the first named `instance`,
//! `instance_id`, `objectId` or `object_id`.
//!
//! Invariants: the result has one position and one label per vertex (and one instance id when
//! present); malformed headers or truncated bodies are errors naming the file and the header
//! line, vertex and property, never panics.

use std::path::Path;

use crate::eval::EvalError;
use crate::scene::ply::Ty;

/// A labelled point cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelledCloud {
    pub positions: Vec<[f32; 3]>,
    pub labels: Vec<u32>,
    pub instances: Option<Vec<u32>>,
    pub colors: Option<Vec<[u8; 3]>>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    Le,
    Be,
}

const LABEL_NAMES: &[&str] = &["label", "semantic", "class", "category_id", "semantic_id"];
const INSTANCE_NAMES: &[&str] = &["instance", "instance_id", "objectId", "object_id"];

/// Parse a label PLY from bytes; `file` names it in errors.
pub fn parse_label_ply(bytes: &[u8], file: &str) -> Result<LabelledCloud, EvalError> {
    let bad = |loc: String, msg: String| EvalError::malformed(file, loc, msg);
    // Header: ASCII lines up to and including "end_header\n".
    let end = find(bytes, b"end_header")
        .ok_or_else(|| bad("header".into(), "no end_header line".into()))?;
    let body_start = bytes[end..]
        .iter()
        .position(|&b| b == b'\n')
        .map(|p| end + p + 1)
        .ok_or_else(|| {
            bad(
                "header".into(),
                "end_header is not followed by a newline".into(),
            )
        })?;
    let header = std::str::from_utf8(&bytes[..end])
        .map_err(|_| bad("header".into(), "header is not UTF-8".into()))?;
    let mut lines = header.lines().enumerate();
    match lines.next() {
        Some((_, l)) if l.trim() == "ply" => {}
        _ => {
            return Err(bad(
                "line 1".into(),
                "the file does not start with \"ply\"".into(),
            ));
        }
    }
    let mut format = None;
    let mut vertex_count: Option<usize> = None;
    let mut props: Vec<(String, Ty)> = Vec::new();
    let mut in_vertex = false;
    let mut seen_element = false;
    for (i, l) in lines {
        let loc = format!("header line {}", i + 1);
        let t: Vec<&str> = l.split_whitespace().collect();
        match t.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, v] => {
                if *v != "1.0" {
                    return Err(bad(loc, format!("unsupported PLY version {v}")));
                }
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Le,
                    "binary_big_endian" => Format::Be,
                    other => return Err(bad(loc, format!("unknown format {other:?}"))),
                });
            }
            ["element", name, n] => {
                let n: usize = n.parse().map_err(|_| {
                    bad(loc.clone(), format!("element count {n:?} is not a number"))
                })?;
                if !seen_element && *name != "vertex" {
                    return Err(bad(
                        loc,
                        format!("the first element must be \"vertex\", found {name:?}"),
                    ));
                }
                if *name == "vertex" {
                    vertex_count = Some(n);
                }
                in_vertex = *name == "vertex";
                seen_element = true;
            }
            ["property", "list", ..] if in_vertex => {
                return Err(bad(
                    loc,
                    "list properties on vertices are not supported".into(),
                ));
            }
            ["property", "list", ..] => {}
            ["property", ty, name] => {
                if !seen_element {
                    return Err(bad(loc, "a property before any element".into()));
                }
                let ty = Ty::parse(ty)
                    .ok_or_else(|| bad(loc.clone(), format!("unknown property type {ty:?}")))?;
                if in_vertex {
                    props.push((name.to_string(), ty));
                }
            }
            _ => return Err(bad(loc, format!("unrecognised header line {l:?}"))),
        }
    }
    let format = format.ok_or_else(|| bad("header".into(), "no format line".into()))?;
    let n = vertex_count.ok_or_else(|| bad("header".into(), "no vertex element".into()))?;
    let find_prop = |names: &[&str]| props.iter().position(|(p, _)| names.contains(&p.as_str()));
    let need = |name: &str| {
        find_prop(&[name])
            .ok_or_else(|| bad("header".into(), format!("vertex has no {name:?} property")))
    };
    let (px, py, pz) = (need("x")?, need("y")?, need("z")?);
    let pl = find_prop(LABEL_NAMES).ok_or_else(|| {
        bad(
            "header".into(),
            format!("vertex has no label property (one of {LABEL_NAMES:?})"),
        )
    })?;
    let pi = find_prop(INSTANCE_NAMES);
    let rgb = match (
        find_prop(&["red"]),
        find_prop(&["green"]),
        find_prop(&["blue"]),
    ) {
        (Some(r), Some(g), Some(b)) => Some([r, g, b]),
        _ => None,
    };
    // Cap the allocation by what the body could hold, so a lying header cannot exhaust memory.
    let body = &bytes[body_start..];
    let stride: usize = props.iter().map(|(_, t)| t.size()).sum();
    if format != Format::Ascii && body.len() < n.saturating_mul(stride) {
        return Err(bad(
            "body".into(),
            format!(
                "truncated: {n} vertices of {stride} bytes need {} bytes, found {}",
                n.saturating_mul(stride),
                body.len()
            ),
        ));
    }
    let mut values = vec![0f64; props.len()];
    let mut out = LabelledCloud {
        positions: Vec::with_capacity(n.min(body.len())),
        labels: Vec::with_capacity(n.min(body.len())),
        instances: pi.map(|_| Vec::new()),
        colors: rgb.map(|_| Vec::new()),
    };
    let mut text_lines = if format == Format::Ascii {
        Some(
            std::str::from_utf8(body)
                .map_err(|_| bad("body".into(), "ASCII body is not UTF-8".into()))?
                .lines(),
        )
    } else {
        None
    };
    for v in 0..n {
        match &mut text_lines {
            Some(lines) => {
                let line = lines.next().ok_or_else(|| {
                    bad(
                        format!("vertex {v}"),
                        format!("truncated: {n} vertices declared, {v} found"),
                    )
                })?;
                let toks: Vec<&str> = line.split_whitespace().collect();
                if toks.len() < props.len() {
                    return Err(bad(
                        format!("vertex {v}"),
                        format!("{} values, expected {}", toks.len(), props.len()),
                    ));
                }
                for (k, (name, _)) in props.iter().enumerate() {
                    values[k] = toks[k].parse::<f64>().map_err(|_| {
                        bad(
                            format!("vertex {v}, property {name}"),
                            format!("{:?} is not a number", toks[k]),
                        )
                    })?;
                }
            }
            None => {
                let mut off = v * stride;
                for (k, (_, t)) in props.iter().enumerate() {
                    values[k] = t.read_f64(&body[off..], format == Format::Be);
                    off += t.size();
                }
            }
        }
        out.positions
            .push([values[px] as f32, values[py] as f32, values[pz] as f32]);
        let label = values[pl];
        if !(label >= 0.0 && label.fract() == 0.0 && label <= u32::MAX as f64) {
            return Err(bad(
                format!("vertex {v}, property {}", props[pl].0),
                format!("label {label} is not a non-negative integer"),
            ));
        }
        out.labels.push(label as u32);
        if let (Some(i), Some(inst)) = (pi, out.instances.as_mut()) {
            let x = values[i];
            if !(x >= 0.0 && x.fract() == 0.0 && x <= u32::MAX as f64) {
                return Err(bad(
                    format!("vertex {v}, property {}", props[i].0),
                    format!("instance {x} is not a non-negative integer"),
                ));
            }
            inst.push(x as u32);
        }
        if let (Some([r, g, b]), Some(c)) = (rgb, out.colors.as_mut()) {
            c.push([values[r] as u8, values[g] as u8, values[b] as u8]);
        }
    }
    Ok(out)
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Read a label PLY from disk.
pub fn load_label_ply(path: &Path) -> Result<LabelledCloud, EvalError> {
    let bytes = std::fs::read(path).map_err(|e| EvalError::io(path, e))?;
    parse_label_ply(&bytes, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::synth::write::{LabelledPoint, write_labelled_ply};

    #[test]
    fn parse_label_ply_reads_ascii_scannet_layout() {
        let text = "ply\nformat ascii 1.0\ncomment scannet\nelement vertex 2\nproperty float x\nproperty float y\n\
property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n\
property ushort label\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
0 1 2 10 20 30 255 5\n3.5 4 5 1 2 3 255 0\n3 0 1 1\n";
        let c = parse_label_ply(text.as_bytes(), "a.ply").unwrap();
        assert_eq!(c.positions, vec![[0.0, 1.0, 2.0], [3.5, 4.0, 5.0]]);
        assert_eq!(c.labels, vec![5, 0]);
        assert_eq!(c.colors.unwrap()[0], [10, 20, 30]);
        assert!(c.instances.is_none());
    }

    #[test]
    fn parse_label_ply_round_trips_our_binary_writer() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("gt.ply");
        let pts = vec![
            LabelledPoint {
                xyz: [1.0, -2.0, 0.5],
                rgb: [1, 2, 3],
                label: 4,
                instance: 17,
            },
            LabelledPoint {
                xyz: [0.0, 0.25, 9.0],
                rgb: [7, 8, 9],
                label: 0,
                instance: 1,
            },
        ];
        write_labelled_ply(&p, &pts).unwrap();
        let c = load_label_ply(&p).unwrap();
        assert_eq!(c.positions, vec![[1.0, -2.0, 0.5], [0.0, 0.25, 9.0]]);
        assert_eq!(c.labels, vec![4, 0]);
        assert_eq!(c.instances, Some(vec![17, 1]));
    }

    #[test]
    fn parse_label_ply_reads_big_endian() {
        let mut b = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty double x\nproperty double y\n\
property double z\nproperty int label\nend_header\n"
            .to_vec();
        for v in [1.5f64, 2.5, 3.5] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        b.extend_from_slice(&7i32.to_be_bytes());
        let c = parse_label_ply(&b, "be.ply").unwrap();
        assert_eq!((c.positions[0], c.labels[0]), ([1.5, 2.5, 3.5], 7));
    }

    #[test]
    fn parse_label_ply_rejects_malformed_input() {
        let head = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n";
        let cases: Vec<(String, &str)> = vec![
            ("plx\nformat ascii 1.0\nend_header\n".into(), "does not start"),
            ("ply\nformat ascii 1.0\nelement vertex 1\n".into(), "no end_header"),
            ("ply\nformat ascii 2.0\nend_header\n".into(), "version"),
            ("ply\nformat weird 1.0\nend_header\n".into(), "unknown format"),
            ("ply\nformat ascii 1.0\nelement face 1\nend_header\n".into(), "first element"),
            ("ply\nformat ascii 1.0\nelement vertex x\nend_header\n".into(), "not a number"),
            (format!("{head}end_header\n0 0 0\n"), "no label property"),
            (format!("{head}property quad label\nend_header\n"), "unknown property type"),
            (format!("{head}property list uchar int label\nend_header\n"), "list properties"),
            (format!("{head}property int label\nend_header\n"), "truncated"),
            (format!("{head}property int label\nend_header\n0 0 0\n"), "3 values"),
            (format!("{head}property int label\nend_header\n0 0 a 1\n"), "property z"),
            (format!("{head}property float label\nend_header\n0 0 0 1.5\n"), "not a non-negative integer"),
            (format!("{head}property int label\nbogus line\nend_header\n"), "unrecognised"),
            ("ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty int label\nend_header\n0123".into(), "truncated"),
        ];
        for (text, needle) in cases {
            let e = parse_label_ply(text.as_bytes(), "bad.ply")
                .unwrap_err()
                .to_string();
            assert!(e.contains("bad.ply") && e.contains(needle), "{text:?}: {e}");
        }
    }
}

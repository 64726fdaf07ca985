//! LERF-OVS ground-truth labels in LangSplat's JSON format: one file per annotated frame,
//! `{"info": {"name", "width", "height"}, "objects": [{"category", "segmentation": [[x, y], …],
//! "bbox": [x0, y0, x1, y1]}, …]}`. Each polygon is filled and the fills are OR-ed per category,
//! giving one binary mask per (frame, text query), the unit of the 2D protocol in
//! [`crate::eval::metrics::frame_query`].
//!
//! Fill rule: pixel (x, y) belongs to a polygon when its centre (x + 0.5, y + 0.5) lies inside
//! by the even-odd rule; vertices may lie outside the image and are clipped by the raster.
//! Invariants: masks are `width × height`, row-major; a category appears once per frame.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value;

use crate::eval::EvalError;

/// One category's ground truth in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LerfCategory {
    pub mask: Vec<bool>,
    /// The annotated boxes `[x0, y0, x1, y1]`, one per object of this category.
    pub boxes: Vec<[f64; 4]>,
}

/// One annotated frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LerfFrame {
    /// Image file name from `info.name`.
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub categories: BTreeMap<String, LerfCategory>,
}

fn field<'a>(v: &'a Value, key: &str, file: &str, at: &str) -> Result<&'a Value, EvalError> {
    v.get(key)
        .ok_or_else(|| EvalError::malformed(file, at, format!("missing field {key:?}")))
}

fn number(v: &Value, file: &str, at: &str) -> Result<f64, EvalError> {
    v.as_f64()
        .filter(|x| x.is_finite())
        .ok_or_else(|| EvalError::malformed(file, at, format!("expected a number, found {v}")))
}

/// Parse one label file's text; `file` names it in errors.
pub fn parse_lerf_json(text: &str, file: &str) -> Result<LerfFrame, EvalError> {
    let doc: Value = serde_json::from_str(text).map_err(|e| {
        EvalError::malformed(
            file,
            format!("line {} column {}", e.line(), e.column()),
            e.to_string(),
        )
    })?;
    let info = field(&doc, "info", file, "top level")?;
    let name = field(info, "name", file, "info")?
        .as_str()
        .ok_or_else(|| EvalError::malformed(file, "info.name", "expected a string"))?
        .to_string();
    let dim = |key: &str| -> Result<u32, EvalError> {
        let v = field(info, key, file, "info")?;
        v.as_u64()
            .filter(|&x| x > 0 && x <= 1 << 15)
            .map(|x| x as u32)
            .ok_or_else(|| {
                EvalError::malformed(
                    file,
                    format!("info.{key}"),
                    format!("expected a positive integer ≤ 32768, found {v}"),
                )
            })
    };
    let (width, height) = (dim("width")?, dim("height")?);
    let objects = field(&doc, "objects", file, "top level")?
        .as_array()
        .ok_or_else(|| EvalError::malformed(file, "objects", "expected an array"))?;
    let mut categories: BTreeMap<String, LerfCategory> = BTreeMap::new();
    for (i, o) in objects.iter().enumerate() {
        let at = format!("objects[{i}]");
        let category = field(o, "category", file, &at)?
            .as_str()
            .ok_or_else(|| {
                EvalError::malformed(file, format!("{at}.category"), "expected a string")
            })?
            .to_string();
        let seg = field(o, "segmentation", file, &at)?
            .as_array()
            .ok_or_else(|| {
                EvalError::malformed(
                    file,
                    format!("{at}.segmentation"),
                    "expected an array of [x, y] points",
                )
            })?;
        let mut poly = Vec::with_capacity(seg.len());
        for (j, p) in seg.iter().enumerate() {
            let pat = format!("{at}.segmentation[{j}]");
            let xy = p.as_array().filter(|a| a.len() == 2).ok_or_else(|| {
                EvalError::malformed(file, &pat, format!("expected [x, y], found {p}"))
            })?;
            poly.push((number(&xy[0], file, &pat)?, number(&xy[1], file, &pat)?));
        }
        if poly.len() < 3 {
            return Err(EvalError::malformed(
                file,
                format!("{at}.segmentation"),
                format!("a polygon needs at least 3 points, found {}", poly.len()),
            ));
        }
        let bbox = match o.get("bbox") {
            None | Some(Value::Null) => None,
            Some(b) => {
                let bat = format!("{at}.bbox");
                let a = b.as_array().filter(|a| a.len() == 4).ok_or_else(|| {
                    EvalError::malformed(
                        file,
                        &bat,
                        format!("expected [x0, y0, x1, y1], found {b}"),
                    )
                })?;
                let mut v = [0.0; 4];
                for k in 0..4 {
                    v[k] = number(&a[k], file, &bat)?;
                }
                Some(v)
            }
        };
        let entry = categories.entry(category).or_insert_with(|| LerfCategory {
            mask: vec![false; (width * height) as usize],
            boxes: Vec::new(),
        });
        fill_polygon(&mut entry.mask, width, height, &poly);
        if let Some(b) = bbox {
            entry.boxes.push(b);
        }
    }
    Ok(LerfFrame {
        name,
        width,
        height,
        categories,
    })
}

/// OR the even-odd fill of `poly` into `mask` (pixel centres).
pub fn fill_polygon(mask: &mut [bool], width: u32, height: u32, poly: &[(f64, f64)]) {
    let w = width as usize;
    let mut xs: Vec<f64> = Vec::new();
    for y in 0..height as usize {
        let yc = y as f64 + 0.5;
        xs.clear();
        for i in 0..poly.len() {
            let (x0, y0) = poly[i];
            let (x1, y1) = poly[(i + 1) % poly.len()];
            // Half-open rule on y so a vertex on the scanline is counted once.
            if (y0 <= yc) != (y1 <= yc) {
                xs.push(x0 + (yc - y0) / (y1 - y0) * (x1 - x0));
            }
        }
        xs.sort_by(f64::total_cmp);
        for pair in xs.chunks_exact(2) {
            // Pixels whose centre x + 0.5 lies in [a, b).
            let a = (pair[0] - 0.5).ceil().max(0.0);
            let b = (pair[1] - 0.5).ceil().min(w as f64);
            let (a, b) = (a as usize, b.max(0.0) as usize);
            for x in a..b.max(a) {
                mask[y * w + x] = true;
            }
        }
    }
}

/// Read every `*.json` label file in `dir`, sorted by file name.
pub fn load_lerf_dir(dir: &Path) -> Result<Vec<LerfFrame>, EvalError> {
    let mut paths: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| EvalError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    paths.sort();
    paths
        .iter()
        .map(|p| {
            let text = std::fs::read_to_string(p).map_err(|e| EvalError::io(p, e))?;
            parse_lerf_json(&text, &p.display().to_string())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"info": {"name": "frame_00001.jpg", "width": 8, "height": 6},
        "objects": [
          {"category": "mug", "segmentation": [[1, 1], [4, 1], [4, 3], [1, 3]], "bbox": [1, 1, 4, 3]},
          {"category": "mug", "segmentation": [[5, 4], [7, 4], [7, 6], [5, 6]], "bbox": [5, 4, 7, 6]},
          {"category": "plate", "segmentation": [[0, 0], [8, 0], [0, 6]]}
        ]}"#;

    #[test]
    fn parse_lerf_json_fills_and_ors_per_category() {
        let f = parse_lerf_json(GOOD, "f.json").unwrap();
        assert_eq!(
            (f.name.as_str(), f.width, f.height),
            ("frame_00001.jpg", 8, 6)
        );
        let mug = &f.categories["mug"];
        // 3×2 + 2×2 pixels from the two rectangles.
        assert_eq!(mug.mask.iter().filter(|&&b| b).count(), 10);
        assert!(mug.mask[8 + 1] && mug.mask[2 * 8 + 3] && !mug.mask[3 * 8 + 1]);
        assert_eq!(mug.boxes.len(), 2);
        assert!(f.categories["plate"].boxes.is_empty());
    }

    #[test]
    fn fill_polygon_triangle_area_matches() {
        // Right triangle with legs 100: ~5000 pixel centres inside.
        let (w, h) = (100u32, 100u32);
        let mut m = vec![false; (w * h) as usize];
        fill_polygon(&mut m, w, h, &[(0.0, 0.0), (100.0, 0.0), (0.0, 100.0)]);
        let n = m.iter().filter(|&&b| b).count() as i64;
        assert!((n - 5000).abs() <= 100, "{n}");
        // Vertices outside the image are clipped, not an error.
        let mut m = vec![false; 16];
        fill_polygon(
            &mut m,
            4,
            4,
            &[(-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0)],
        );
        assert!(m.iter().all(|&b| b));
    }

    #[test]
    fn parse_lerf_json_rejects_malformed_input() {
        let cases = [
            ("not json", "line 1"),
            (r#"{"objects": []}"#, "missing field \"info\""),
            (
                r#"{"info": {"name": "a", "width": 0, "height": 4}, "objects": []}"#,
                "info.width",
            ),
            (
                r#"{"info": {"name": 3, "width": 2, "height": 4}, "objects": []}"#,
                "info.name",
            ),
            (
                r#"{"info": {"name": "a", "width": 2, "height": 4}, "objects": {}}"#,
                "objects",
            ),
            (
                r#"{"info": {"name": "a", "width": 2, "height": 4}, "objects": [{"segmentation": []}]}"#,
                "category",
            ),
            (
                r#"{"info": {"name": "a", "width": 2, "height": 4}, "objects": [{"category": "x", "segmentation": [[0,0],[1,1]]}]}"#,
                "at least 3",
            ),
            (
                r#"{"info": {"name": "a", "width": 2, "height": 4}, "objects": [{"category": "x", "segmentation": [[0,0],[1,"a"],[1,0]]}]}"#,
                "segmentation[1]",
            ),
            (
                r#"{"info": {"name": "a", "width": 2, "height": 4}, "objects": [{"category": "x", "segmentation": [[0,0],[1,1,2],[1,0]]}]}"#,
                "segmentation[1]",
            ),
            (
                r#"{"info": {"name": "a", "width": 2, "height": 4}, "objects": [{"category": "x", "segmentation": [[0,0],[1,1],[1,0]], "bbox": [1,2]}]}"#,
                "bbox",
            ),
        ];
        for (text, needle) in cases {
            let e = parse_lerf_json(text, "bad.json").unwrap_err();
            let msg = e.to_string();
            assert!(
                msg.contains("bad.json") && msg.contains(needle),
                "{text}: {msg}"
            );
            assert!(e.is_user_error());
        }
    }
}

//! Pure post-processing of the perception stage, free of models: box IoU and greedy NMS, SAM's
//! stability score, point grids and crop boxes of automatic mask generation, binary-mask
//! operations (bounding box, IoU, small-region removal), the eq. 1 mask matching and the eq. 2
//! pair selection.
//!
//! Conventions: boxes are `[x0, y0, x1, y1]` in pixels with exclusive max; masks are row-major
//! `bool` buffers of `w * h`. All functions are deterministic: ties keep the lower index first.

use super::config::PairConfig;
use super::text::cosine;

/// A binary mask, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    pub w: usize,
    pub h: usize,
    pub data: Vec<bool>,
}

impl Mask {
    pub fn new(w: usize, h: usize) -> Mask {
        Mask {
            w,
            h,
            data: vec![false; w * h],
        }
    }
    pub fn area(&self) -> usize {
        self.data.iter().filter(|b| **b).count()
    }
    /// Tight box with exclusive max, or `None` when empty.
    pub fn bbox(&self) -> Option<[f32; 4]> {
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0usize, 0usize);
        for y in 0..self.h {
            let row = &self.data[y * self.w..(y + 1) * self.w];
            if let Some(first) = row.iter().position(|b| *b) {
                let last = row.iter().rposition(|b| *b).unwrap_or(first);
                x0 = x0.min(first);
                x1 = x1.max(last + 1);
                y0 = y0.min(y);
                y1 = y + 1;
            }
        }
        (x0 != usize::MAX).then_some([x0 as f32, y0 as f32, x1 as f32, y1 as f32])
    }
}

/// A mask stored inside its bounding box: `mask` covers `[x0, x0 + mask.w) × [y0, y0 + mask.h)`
/// of a larger frame. Keeps memory proportional to the mask, not the image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Region {
    pub x0: usize,
    pub y0: usize,
    pub mask: Mask,
}

impl Region {
    /// The tight region of a mask that sits at `(ox, oy)` in the frame; `None` when empty.
    pub fn from_mask(m: &Mask, ox: usize, oy: usize) -> Option<Region> {
        let b = m.bbox()?;
        let (x0, y0, x1, y1) = (b[0] as usize, b[1] as usize, b[2] as usize, b[3] as usize);
        let mut local = Mask::new(x1 - x0, y1 - y0);
        for y in y0..y1 {
            local.data[(y - y0) * local.w..(y - y0 + 1) * local.w]
                .copy_from_slice(&m.data[y * m.w + x0..y * m.w + x1]);
        }
        Some(Region {
            x0: ox + x0,
            y0: oy + y0,
            mask: local,
        })
    }
    /// Box in frame pixels, exclusive max.
    pub fn bbox(&self) -> [f32; 4] {
        [
            self.x0 as f32,
            self.y0 as f32,
            (self.x0 + self.mask.w) as f32,
            (self.y0 + self.mask.h) as f32,
        ]
    }
    pub fn area(&self) -> usize {
        self.mask.area()
    }
    /// Whether frame pixel `(x, y)` is in the mask.
    pub fn contains(&self, x: usize, y: usize) -> bool {
        x >= self.x0
            && y >= self.y0
            && x < self.x0 + self.mask.w
            && y < self.y0 + self.mask.h
            && self.mask.data[(y - self.y0) * self.mask.w + (x - self.x0)]
    }
    /// The full-frame mask (for tests and exports).
    pub fn to_frame(&self, w: usize, h: usize) -> Mask {
        let mut m = Mask::new(w, h);
        for y in 0..self.mask.h {
            for x in 0..self.mask.w {
                if self.mask.data[y * self.mask.w + x] && x + self.x0 < w && y + self.y0 < h {
                    m.data[(y + self.y0) * w + x + self.x0] = true;
                }
            }
        }
        m
    }
    /// SAM's small-region clean-up on the region (holes, then islands). The region is padded
    /// by one background pixel so that a notch open to the outside is not taken for a hole.
    /// Returns whether the mask changed; the region is re-tightened.
    pub fn clean(&mut self, area_thresh: usize) -> bool {
        let (w, h) = (self.mask.w + 2, self.mask.h + 2);
        let mut padded = Mask::new(w, h);
        for y in 0..self.mask.h {
            padded.data[(y + 1) * w + 1..(y + 1) * w + 1 + self.mask.w]
                .copy_from_slice(&self.mask.data[y * self.mask.w..(y + 1) * self.mask.w]);
        }
        let a = remove_small_regions_inner(&mut padded, area_thresh, RegionMode::Holes, true);
        let b = remove_small_regions_inner(&mut padded, area_thresh, RegionMode::Islands, false);
        if a || b {
            let (ox, oy) = (
                (self.x0 as isize - 1) as usize,
                (self.y0 as isize - 1) as usize,
            );
            if let Some(r) = Region::from_mask(&padded, 0, 0) {
                *self = Region {
                    x0: r.x0.wrapping_add(ox),
                    y0: r.y0.wrapping_add(oy),
                    mask: r.mask,
                };
            }
        }
        a || b
    }
}

/// IoU of two regions of the same frame.
pub fn region_iou(a: &Region, b: &Region) -> f32 {
    let (ba, bb) = (a.bbox(), b.bbox());
    let inter_box = [
        ba[0].max(bb[0]),
        ba[1].max(bb[1]),
        ba[2].min(bb[2]),
        ba[3].min(bb[3]),
    ];
    let mut inter = 0usize;
    if inter_box[2] > inter_box[0] && inter_box[3] > inter_box[1] {
        for y in inter_box[1] as usize..inter_box[3] as usize {
            for x in inter_box[0] as usize..inter_box[2] as usize {
                inter += (a.contains(x, y) && b.contains(x, y)) as usize;
            }
        }
    }
    let union = a.area() + b.area() - inter;
    if union == 0 {
        0.0
    } else {
        inter as f32 / union as f32
    }
}

/// Eq. 1 on regions: index of the candidate with the highest IoU with `target` (> 0).
pub fn best_region_match<'a>(
    target: &Region,
    candidates: impl IntoIterator<Item = &'a Region>,
) -> Option<(usize, f32)> {
    let mut best: Option<(usize, f32)> = None;
    for (j, c) in candidates.into_iter().enumerate() {
        let iou = region_iou(target, c);
        if iou > 0.0 && best.is_none_or(|(_, b)| iou > b) {
            best = Some((j, iou));
        }
    }
    best
}

/// Area of a box (0 when degenerate).
pub fn box_area(b: &[f32; 4]) -> f32 {
    (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)
}

/// Intersection area of two boxes.
pub fn box_intersection(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    w * h
}

/// Intersection over union of two boxes (0 when both are empty).
pub fn box_iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let i = box_intersection(a, b);
    let u = box_area(a) + box_area(b) - i;
    if u <= 0.0 { 0.0 } else { i / u }
}

/// Greedy non-maximum suppression: visit boxes by descending score (ties: lower index first),
/// keep a box unless its IoU with an already kept box exceeds `iou_thresh`. Returns kept indices
/// in visiting order.
pub fn nms(boxes: &[[f32; 4]], scores: &[f32], iou_thresh: f32) -> Vec<usize> {
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    order.sort_by(|a, b| scores[*b].total_cmp(&scores[*a]).then(a.cmp(b)));
    let mut keep: Vec<usize> = Vec::new();
    for i in order {
        if keep
            .iter()
            .all(|k| box_iou(&boxes[*k], &boxes[i]) <= iou_thresh)
        {
            keep.push(i);
        }
    }
    keep
}

/// SAM's stability score: |logits > t + offset| / |logits > t − offset| (1 when both are 0).
pub fn stability_score(logits: &[f32], threshold: f32, offset: f32) -> f32 {
    let (mut inter, mut union) = (0usize, 0usize);
    for v in logits {
        if *v > threshold + offset {
            inter += 1;
        }
        if *v > threshold - offset {
            union += 1;
        }
    }
    if union == 0 {
        1.0
    } else {
        inter as f32 / union as f32
    }
}

/// `n × n` points at cell centres of the unit square, row by row (`[x, y]` in [0, 1]).
pub fn point_grid(n: usize) -> Vec<[f32; 2]> {
    let off = 1.0 / (2.0 * n as f32);
    let step = |i: usize| off + i as f32 * (1.0 - 2.0 * off) / ((n.max(2) - 1) as f32);
    let coord = |i: usize| if n == 1 { 0.5 } else { step(i) };
    let mut pts = Vec::with_capacity(n * n);
    for y in 0..n {
        for x in 0..n {
            pts.push([coord(x), coord(y)]);
        }
    }
    pts
}

/// SAM's crop boxes: the whole image (layer 0), then for layer `i ≥ 1` a `2^i × 2^i` grid of
/// overlapping crops. Returns `([x0, y0, x1, y1], layer)` in integer pixels.
pub fn crop_boxes(w: u32, h: u32, n_layers: u32, overlap_ratio: f32) -> Vec<([u32; 4], u32)> {
    let mut out = vec![([0, 0, w, h], 0)];
    let short = w.min(h) as f32;
    for layer in 0..n_layers {
        let n = 2u32.pow(layer + 1);
        let overlap = (overlap_ratio * short * (2.0 / n as f32)) as u32;
        let cw = (overlap * (n - 1) + w).div_ceil(n);
        let ch = (overlap * (n - 1) + h).div_ceil(n);
        for iy in 0..n {
            for ix in 0..n {
                let x0 = (cw - overlap) * ix;
                let y0 = (ch - overlap) * iy;
                out.push(([x0, y0, (x0 + cw).min(w), (y0 + ch).min(h)], layer + 1));
            }
        }
    }
    out
}

/// True when a box (in image pixels) touches the crop's border where that border is not the
/// image's border: the mask was cut by the crop and a larger crop sees it whole.
pub fn near_crop_edge(b: &[f32; 4], crop: &[u32; 4], w: u32, h: u32, atol: f32) -> bool {
    let crop_f = crop.map(|v| v as f32);
    let img = [0.0, 0.0, w as f32, h as f32];
    (0..4).any(|i| (b[i] - crop_f[i]).abs() <= atol && (b[i] - img[i]).abs() > atol)
}

/// IoU of two masks of the same size (0 when both are empty).
pub fn mask_iou(a: &Mask, b: &Mask) -> f32 {
    let (mut i, mut u) = (0usize, 0usize);
    for (x, y) in a.data.iter().zip(&b.data) {
        i += (*x && *y) as usize;
        u += (*x || *y) as usize;
    }
    if u == 0 { 0.0 } else { i as f32 / u as f32 }
}

/// Eq. 1: the index of the candidate with the highest IoU with `target`, and that IoU.
/// `None` when there are no candidates or none overlaps.
pub fn best_match<'a>(
    target: &Mask,
    candidates: impl IntoIterator<Item = &'a Mask>,
) -> Option<(usize, f32)> {
    let mut best: Option<(usize, f32)> = None;
    for (j, c) in candidates.into_iter().enumerate() {
        let iou = mask_iou(target, c);
        if iou > 0.0 && best.is_none_or(|(_, b)| iou > b) {
            best = Some((j, iou));
        }
    }
    best
}

/// Connected components (8-connectivity) of pixels where `fg` is true; returns a label per
/// pixel (0 = background, 1.. = component) and each component's size (index 0 unused).
pub fn components(fg: &[bool], w: usize, h: usize) -> (Vec<u32>, Vec<usize>) {
    let mut label = vec![0u32; w * h];
    let mut sizes = vec![0usize];
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !fg[start] || label[start] != 0 {
            continue;
        }
        let id = sizes.len() as u32;
        let mut size = 0;
        label[start] = id;
        stack.push(start);
        while let Some(p) = stack.pop() {
            size += 1;
            let (x, y) = ((p % w) as isize, (p / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                        continue;
                    }
                    let q = ny as usize * w + nx as usize;
                    if fg[q] && label[q] == 0 {
                        label[q] = id;
                        stack.push(q);
                    }
                }
            }
        }
        sizes.push(size);
    }
    (label, sizes)
}

/// Which kind of small region [`remove_small_regions`] removes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RegionMode {
    /// Fill background components smaller than the threshold.
    Holes,
    /// Drop foreground components smaller than the threshold (the largest is always kept).
    Islands,
}

/// SAM's small-region clean-up. Returns whether the mask changed.
pub fn remove_small_regions(mask: &mut Mask, area_thresh: usize, mode: RegionMode) -> bool {
    remove_small_regions_inner(mask, area_thresh, mode, false)
}

/// As [`remove_small_regions`]; with `protect_border`, components touching the mask's border
/// are never removed (used on padded regions, whose border is the outside world).
fn remove_small_regions_inner(
    mask: &mut Mask,
    area_thresh: usize,
    mode: RegionMode,
    protect_border: bool,
) -> bool {
    let (w, h) = (mask.w, mask.h);
    let fg: Vec<bool> = match mode {
        RegionMode::Holes => mask.data.iter().map(|b| !*b).collect(),
        RegionMode::Islands => mask.data.clone(),
    };
    let (label, sizes) = components(&fg, w, h);
    let small: Vec<bool> = sizes.iter().map(|s| *s < area_thresh).collect();
    let mut drop = small.clone();
    drop[0] = false;
    if protect_border {
        for y in 0..h {
            for x in 0..w {
                if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                    drop[label[y * w + x] as usize] = false;
                }
            }
        }
    }
    if mode == RegionMode::Islands && sizes.len() > 1 && drop[1..].iter().all(|d| *d) {
        // Keep the largest island rather than deleting the whole mask.
        let largest = (1..sizes.len())
            .max_by_key(|i| (sizes[*i], usize::MAX - i))
            .unwrap_or(1);
        drop[largest] = false;
    }
    if !drop.iter().any(|d| *d) {
        return false;
    }
    let mut changed = false;
    for (p, l) in label.iter().enumerate() {
        if *l != 0 && drop[*l as usize] {
            mask.data[p] = mode == RegionMode::Holes;
            changed = true;
        }
    }
    changed
}

/// Eq. 2: object pairs `(i, j)`, `i < j`, whose features have cosine > θ, whose boxes overlap,
/// or (when configured) whose box centres are closer than `ratio × diagonal`. At most
/// `max_pairs`, closest centres first.
pub fn select_pairs(
    boxes: &[[f32; 4]],
    features: &[Vec<f32>],
    w: u32,
    h: u32,
    cfg: &PairConfig,
) -> Vec<(usize, usize)> {
    let diag = ((w as f32).powi(2) + (h as f32).powi(2)).sqrt();
    let centre = |b: &[f32; 4]| [(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0];
    let mut pairs: Vec<(f32, usize, usize)> = Vec::new();
    for i in 0..boxes.len() {
        for j in i + 1..boxes.len() {
            let sim = match (features.get(i), features.get(j)) {
                (Some(a), Some(b)) if !a.is_empty() && !b.is_empty() => cosine(a, b),
                _ => f32::NEG_INFINITY,
            };
            let overlap = box_intersection(&boxes[i], &boxes[j]) > 0.0;
            let (ci, cj) = (centre(&boxes[i]), centre(&boxes[j]));
            let dist = ((ci[0] - cj[0]).powi(2) + (ci[1] - cj[1]).powi(2)).sqrt();
            let near = cfg.centre_distance_ratio.is_some_and(|r| dist < r * diag);
            if sim > cfg.clip_threshold || overlap || near {
                pairs.push((dist, i, j));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    pairs.truncate(cfg.max_pairs);
    pairs.into_iter().map(|(_, i, j)| (i, j)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask_from(rows: &[&str]) -> Mask {
        let h = rows.len();
        let w = rows[0].len();
        Mask {
            w,
            h,
            data: rows
                .iter()
                .flat_map(|r| r.chars().map(|c| c == '#'))
                .collect(),
        }
    }

    #[test]
    fn box_iou_matches_hand_computed_value() {
        // Overlap 1×2 = 2; union 4 + 4 − 2 = 6.
        assert!((box_iou(&[0.0, 0.0, 2.0, 2.0], &[1.0, 0.0, 3.0, 2.0]) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(box_iou(&[0.0, 0.0, 1.0, 1.0], &[2.0, 2.0, 3.0, 3.0]), 0.0);
        assert_eq!(box_iou(&[0.0, 0.0, 0.0, 0.0], &[0.0, 0.0, 0.0, 0.0]), 0.0);
    }

    #[test]
    fn nms_suppresses_overlaps_above_threshold_only() {
        let boxes = [
            [0.0, 0.0, 10.0, 10.0],
            [1.0, 0.0, 11.0, 10.0],
            [20.0, 20.0, 30.0, 30.0],
            [0.0, 0.0, 10.0, 5.0],
        ];
        let scores = [0.9, 0.95, 0.5, 0.8];
        // IoU(0,1) = 90/110 = 0.818; IoU(1,3) = 45/105 = 0.43; IoU(0,3) = 0.5.
        assert_eq!(nms(&boxes, &scores, 0.7), vec![1, 3, 2]);
        assert_eq!(nms(&boxes, &scores, 0.2), vec![1, 2]);
        assert_eq!(nms(&boxes, &scores, 0.9), vec![1, 0, 3, 2]);
    }

    #[test]
    fn nms_breaks_score_ties_by_index() {
        let boxes = [[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0]];
        assert_eq!(nms(&boxes, &[0.5, 0.5], 0.5), vec![0]);
    }

    #[test]
    fn stability_score_matches_hand_computed_value() {
        // > 1: {2, 3} = 2; > -1: {0, 0.5, 2, 3} = 4.
        let logits = [-2.0, 0.0, 0.5, 2.0, 3.0, -1.5];
        assert_eq!(stability_score(&logits, 0.0, 1.0), 0.5);
        assert_eq!(stability_score(&[-5.0, -6.0], 0.0, 1.0), 1.0);
    }

    #[test]
    fn point_grid_has_cell_centres() {
        let g = point_grid(2);
        assert_eq!(
            g,
            vec![[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]]
        );
        assert_eq!(point_grid(1), vec![[0.5, 0.5]]);
        let g4 = point_grid(4);
        assert_eq!(g4.len(), 16);
        assert!((g4[1][0] - 0.375).abs() < 1e-6);
    }

    #[test]
    fn crop_boxes_cover_image_with_overlap() {
        let c = crop_boxes(100, 50, 1, 0.5);
        assert_eq!(c[0], ([0, 0, 100, 50], 0));
        // overlap = int(0.5 * 50 * 1) = 25; cw = ceil((25 + 100)/2) = 63; ch = ceil(75/2) = 38.
        assert_eq!(c.len(), 5);
        assert_eq!(c[1], ([0, 0, 63, 38], 1));
        assert_eq!(c[2], ([38, 0, 100, 38], 1));
        assert_eq!(c[4], ([38, 13, 100, 50], 1));
    }

    #[test]
    fn near_crop_edge_ignores_image_border() {
        let crop = [0, 0, 50, 50];
        assert!(!near_crop_edge(
            &[0.0, 0.0, 10.0, 10.0],
            &crop,
            100,
            100,
            2.0
        ));
        assert!(near_crop_edge(
            &[10.0, 10.0, 49.0, 20.0],
            &crop,
            100,
            100,
            2.0
        ));
    }

    #[test]
    fn mask_bbox_and_area_are_tight() {
        let m = mask_from(&["....", ".##.", "..#.", "...."]);
        assert_eq!(m.area(), 3);
        assert_eq!(m.bbox(), Some([1.0, 1.0, 3.0, 3.0]));
        assert_eq!(Mask::new(3, 3).bbox(), None);
    }

    #[test]
    fn best_match_picks_highest_iou() {
        let t = mask_from(&["##..", "##..", "....", "...."]);
        let a = mask_from(&["#...", "....", "....", "...."]); // 1/4
        let b = mask_from(&["###.", "###.", "....", "...."]); // 4/6
        let c = mask_from(&["....", "....", "..##", "..##"]); // 0
        assert_eq!(best_match(&t, [&a, &b, &c]), Some((1, 4.0 / 6.0)));
        assert_eq!(best_match(&t, [&c]), None);
    }

    #[test]
    fn remove_small_regions_fills_holes_and_drops_islands() {
        let mut m = mask_from(&["#####....", "#.###...#", "#####....", "........."]);
        assert!(remove_small_regions(&mut m, 2, RegionMode::Holes));
        assert!(m.data[9 + 1], "hole filled");
        assert!(remove_small_regions(&mut m, 2, RegionMode::Islands));
        assert!(!m.data[9 + 8], "island dropped");
        assert_eq!(m.area(), 15);
        assert!(!remove_small_regions(&mut m, 2, RegionMode::Islands));
        // An all-small mask keeps its largest island.
        let mut s = mask_from(&["#..##"]);
        assert!(remove_small_regions(&mut s, 10, RegionMode::Islands));
        assert_eq!(s.data, vec![false, false, false, true, true]);
    }

    #[test]
    fn region_iou_equals_full_frame_iou() {
        let a = mask_from(&["##...", "##...", ".....", "....."]);
        let b = mask_from(&[".###.", ".###.", ".....", "....."]);
        let (ra, rb) = (
            Region::from_mask(&a, 0, 0).unwrap(),
            Region::from_mask(&b, 0, 0).unwrap(),
        );
        assert_eq!(ra.bbox(), [0.0, 0.0, 2.0, 2.0]);
        assert_eq!(region_iou(&ra, &rb), mask_iou(&a, &b));
        assert_eq!(region_iou(&ra, &rb), 2.0 / 8.0);
        assert_eq!(ra.to_frame(5, 4), a);
        assert_eq!(best_region_match(&ra, [&rb, &ra]), Some((1, 1.0)));
    }

    #[test]
    fn region_clean_keeps_open_notch_and_fills_hole() {
        // A notch open at the top edge of the box is not a hole; the enclosed pixel is.
        let m = mask_from(&[
            ".......", ".##.###", ".######", ".##.###", ".######", ".......",
        ]);
        let mut r = Region::from_mask(&m, 10, 20).unwrap();
        assert!(r.clean(3));
        let f = r.to_frame(30, 30);
        assert!(!f.data[21 * 30 + 13], "open notch stays");
        assert!(f.data[23 * 30 + 13], "hole filled");
        assert_eq!((r.x0, r.y0), (11, 21));
        // A tiny mask at the frame origin is left alone (its outside is not a hole).
        let mut t = Region::from_mask(&mask_from(&["#."]), 0, 0).unwrap();
        assert!(!t.clean(100));
        assert_eq!((t.x0, t.y0, t.area()), (0, 0, 1));
    }

    #[test]
    fn components_use_8_connectivity() {
        let m = mask_from(&["#..", ".#.", "..#", "#.."]);
        let (_, sizes) = components(&m.data, 3, 4);
        assert_eq!(sizes, vec![0, 3, 1]);
    }

    #[test]
    fn select_pairs_uses_similarity_overlap_and_distance() {
        let cfg = PairConfig {
            clip_threshold: 0.8,
            centre_distance_ratio: None,
            max_pairs: 10,
        };
        let boxes = [
            [0.0, 0.0, 10.0, 10.0],
            [5.0, 5.0, 15.0, 15.0],
            [80.0, 80.0, 90.0, 90.0],
            [0.0, 80.0, 10.0, 90.0],
        ];
        let f = vec![
            vec![1.0, 0.0],
            vec![0.0, 1.0],
            vec![0.9, 0.1],
            vec![0.0, 1.0],
        ];
        // (0,1) overlap; (0,2) cos = 0.994 > 0.8; (1,3) cos = 1.
        assert_eq!(
            select_pairs(&boxes, &f, 100, 100, &cfg),
            vec![(0, 1), (1, 3), (0, 2)]
        );
        let near = PairConfig {
            clip_threshold: 2.0,
            centre_distance_ratio: Some(0.3),
            ..cfg.clone()
        };
        // diagonal 141.4 → 42.4: (0,1) dist 7.1; (0,3) dist 80 no; (2,3) dist 80 no.
        assert_eq!(select_pairs(&boxes, &f, 100, 100, &near), vec![(0, 1)]);
        let capped = PairConfig {
            max_pairs: 1,
            ..cfg
        };
        assert_eq!(select_pairs(&boxes, &f, 100, 100, &capped), vec![(0, 1)]);
    }
}

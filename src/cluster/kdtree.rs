//! An exact k-d tree over the rows of a G-space table (runtime dimension), for the centre
//! searches of the follow stage and BIRCH's global step.
//!
//! Why not kiddo (which the point-geometry code uses in 3-D): kiddo fixes the dimension at
//! compile time and splits dimensions in turn, while G = [w·I, XYZ] has `feature_dim + 3`
//! dimensions chosen at run time and very unequal spreads (the features of one object sit in
//! a small ball, its positions spread over metres); and the follow stage needs answers equal,
//! bit for bit, to a brute-force scan, plus farthest-point bounds, which kiddo does not offer.
//!
//! Build: each node splits its points at the median of its widest dimension (ties by row
//! index) until at most [`LEAF`] points remain. A leaf's points are stored column by column, so
//! the distances from a query to all of them are one vectorised loop per dimension; inner nodes
//! keep their split (dimension and value) and their points' bounding box. Nearest and radius
//! queries descend the nearer child first and bound the farther one by the distance to its
//! cell, updated incrementally along the split dimension (Arya & Mount), so a node costs O(1)
//! besides its leaf scans; farthest queries bound nodes by their bounding boxes.
//!
//! Invariants: every answer is the one a scan over the rows in index order gives. Squared
//! distances are summed over the dimensions in order, in f32, exactly as [`super::dist2`]
//! does, so they are the same numbers; ties go to the lower row index; bounds are loosened by
//! a relative 1e-4 before pruning, so rounding in a bound can never skip the true answer.
//! Queries take `&self` and can run from many threads.

/// Most points per leaf.
pub const LEAF: usize = 16;

const NONE: u32 = u32::MAX;

#[derive(Debug, Clone, Copy)]
struct Node {
    /// Points `start..end` in leaf order.
    start: u32,
    end: u32,
    /// Children; `NONE` for a leaf.
    left: u32,
    right: u32,
    /// Inner nodes: the left child's points have `x[dim] ≤ split`, the right's `≥ split`.
    dim: u32,
    split: f32,
}

/// The tree. Row ids are the indices of the rows it was built from.
#[derive(Debug, Clone)]
pub struct KdTree {
    dim: usize,
    /// Points in leaf order, each leaf's block column-major (`dim` columns of its points).
    pts: Vec<f32>,
    /// Row id of each point in leaf order.
    ids: Vec<u32>,
    nodes: Vec<Node>,
    /// Per node: `dim` lower then `dim` upper bounds of its points.
    bbox: Vec<f32>,
}

#[inline]
fn d2(a: &[f32], b: &[f32]) -> f32 {
    let mut s = 0.0f32;
    for (x, y) in a.iter().zip(b) {
        let t = x - y;
        s += t * t;
    }
    s
}

/// A lower bound is trusted only after this relative slack (rounding in a sum of squares and
/// in the incremental cell distance).
#[inline]
fn loose(v: f32) -> f32 {
    v * (1.0 + 1e-4) + f32::MIN_POSITIVE
}

/// Nodes (children numbered from 0) and bounding boxes of a subtree under construction.
#[derive(Default)]
struct Fragment {
    nodes: Vec<Node>,
    bbox: Vec<f32>,
}

impl Fragment {
    /// Appends the subtree to a node array in which it starts at index `base`.
    fn append_to(self, nodes: &mut Vec<Node>, bbox: &mut Vec<f32>, base: u32) {
        nodes.extend(self.nodes.into_iter().map(|mut nd| {
            if nd.left != NONE {
                nd.left += base;
                nd.right += base;
            }
            nd
        }));
        bbox.extend_from_slice(&self.bbox);
    }
}

/// Subtrees at least this large build their two children in parallel.
const PARALLEL_BUILD: usize = 1 << 13;

/// Builds the subtree over `order[..]` (at `offset` in the final order) into `frag` in
/// pre-order, returning its root's index in `frag`. The two children of a large node are
/// built in parallel as fragments of their own and appended left then right, which numbers
/// the nodes exactly as a serial pre-order build does.
fn build_fragment(
    rows: &[f32],
    dim: usize,
    order: &mut [u32],
    offset: usize,
    frag: &mut Fragment,
) -> u32 {
    let mut lo = vec![f32::INFINITY; dim];
    let mut hi = vec![f32::NEG_INFINITY; dim];
    for &i in order.iter() {
        let r = &rows[i as usize * dim..(i as usize + 1) * dim];
        for d in 0..dim {
            lo[d] = lo[d].min(r[d]);
            hi[d] = hi[d].max(r[d]);
        }
    }
    let me = frag.nodes.len() as u32;
    frag.nodes.push(Node {
        start: offset as u32,
        end: (offset + order.len()) as u32,
        left: NONE,
        right: NONE,
        dim: 0,
        split: 0.0,
    });
    frag.bbox.extend_from_slice(&lo);
    frag.bbox.extend_from_slice(&hi);
    let (widest, spread) = (0..dim)
        .map(|d| (d, hi[d] - lo[d]))
        .fold((0, -1.0f32), |b, c| if c.1 > b.1 { c } else { b });
    if order.len() <= LEAF || spread <= 0.0 {
        return me;
    }
    let n = order.len();
    let mid = n / 2;
    let key = |i: u32| rows[i as usize * dim + widest];
    order.select_nth_unstable_by(mid, |&a, &b| key(a).total_cmp(&key(b)).then(a.cmp(&b)));
    let split = key(order[mid]);
    let (l, r) = order.split_at_mut(mid);
    let (left, right) = if n >= PARALLEL_BUILD {
        let (mut fl, mut fr) = (Fragment::default(), Fragment::default());
        rayon::join(
            || build_fragment(rows, dim, l, offset, &mut fl),
            || build_fragment(rows, dim, r, offset + mid, &mut fr),
        );
        let left = frag.nodes.len() as u32;
        let n_left = fl.nodes.len() as u32;
        fl.append_to(&mut frag.nodes, &mut frag.bbox, left);
        let right = left + n_left;
        fr.append_to(&mut frag.nodes, &mut frag.bbox, right);
        (left, right)
    } else {
        let left = build_fragment(rows, dim, l, offset, frag);
        let right = build_fragment(rows, dim, r, offset + mid, frag);
        (left, right)
    };
    let nd = &mut frag.nodes[me as usize];
    nd.left = left;
    nd.right = right;
    nd.dim = widest as u32;
    nd.split = split;
    me
}

impl KdTree {
    /// A tree over the rows of `rows` (stride `dim`; `dim ≥ 1`). An empty table gives an
    /// empty tree, whose queries find nothing.
    pub fn new(rows: &[f32], dim: usize) -> KdTree {
        assert!(dim >= 1, "dimension 0");
        let n = rows.len() / dim;
        assert!(n < NONE as usize, "too many rows");
        let mut order: Vec<u32> = (0..n as u32).collect();
        let mut t = KdTree {
            dim,
            pts: vec![0.0; n * dim],
            ids: Vec::with_capacity(n),
            nodes: Vec::new(),
            bbox: Vec::new(),
        };
        if n > 0 {
            // The whole tree is one fragment, its root node 0.
            let mut frag = Fragment {
                nodes: Vec::with_capacity(2 * n / LEAF + 2),
                bbox: Vec::new(),
            };
            build_fragment(rows, dim, &mut order, 0, &mut frag);
            (t.nodes, t.bbox) = (frag.nodes, frag.bbox);
            t.ids = order;
            // Leaf blocks, column-major.
            for k in 0..t.nodes.len() {
                let nd = t.nodes[k];
                if nd.left != NONE {
                    continue;
                }
                let (s, e) = (nd.start as usize, nd.end as usize);
                let m = e - s;
                for (p, &id) in t.ids[s..e].iter().enumerate() {
                    let row = &rows[id as usize * dim..(id as usize + 1) * dim];
                    for (d, &v) in row.iter().enumerate() {
                        t.pts[s * dim + d * m + p] = v;
                    }
                }
            }
        }
        t
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Squared distances from `x` to the points of leaf `nd`, into `acc`.
    #[inline]
    fn leaf_distances(&self, nd: Node, x: &[f32], acc: &mut [f32; LEAF]) -> usize {
        let (s, e) = (nd.start as usize, nd.end as usize);
        let m = e - s;
        if m > LEAF {
            // Only a leaf of identical points can exceed LEAF; it is scanned row by row below.
            return m;
        }
        let block = &self.pts[s * self.dim..e * self.dim];
        let acc = &mut acc[..m];
        acc.fill(0.0);
        for (d, &xd) in x.iter().enumerate() {
            for (a, &c) in acc.iter_mut().zip(&block[d * m..(d + 1) * m]) {
                let t = xd - c;
                *a += t * t;
            }
        }
        m
    }

    /// The distance from `x` to point `k` of a leaf block of `m` points starting at `s`.
    fn point_distance(&self, s: usize, m: usize, k: usize, x: &[f32]) -> f32 {
        let block = &self.pts[s * self.dim..(s + m) * self.dim];
        let mut acc = 0.0f32;
        for (d, &xd) in x.iter().enumerate() {
            let t = xd - block[d * m + k];
            acc += t * t;
        }
        acc
    }

    /// Calls `f(row id, squared distance)` for every point of leaf `nd`.
    #[inline]
    fn scan_leaf(&self, nd: Node, x: &[f32], mut f: impl FnMut(u32, f32)) {
        let mut acc = [0.0f32; LEAF];
        let m = self.leaf_distances(nd, x, &mut acc);
        let s = nd.start as usize;
        if m <= LEAF {
            for (p, &d) in acc[..m].iter().enumerate() {
                f(self.ids[s + p], d);
            }
        } else {
            for p in 0..m {
                f(self.ids[s + p], self.point_distance(s, m, p, x));
            }
        }
    }

    fn lo(&self, node: u32) -> &[f32] {
        let o = node as usize * 2 * self.dim;
        &self.bbox[o..o + self.dim]
    }

    fn hi(&self, node: u32) -> &[f32] {
        let o = node as usize * 2 * self.dim + self.dim;
        &self.bbox[o..o + self.dim]
    }

    /// Largest squared distance from `x` to the node's bounding box.
    #[inline]
    fn box_max(&self, node: u32, x: &[f32]) -> f32 {
        let mut s = 0.0f32;
        for ((&v, &l), &h) in x.iter().zip(self.lo(node)).zip(self.hi(node)) {
            let t = (v - l).abs().max((h - v).abs());
            s += t * t;
        }
        s
    }

    /// Runs `f` with a zeroed per-dimension offset buffer for the incremental cell distance:
    /// on the stack for up to 32 dimensions (every G-space of the project), so a query
    /// allocates nothing.
    #[inline]
    fn with_offsets<R>(&self, f: impl FnOnce(&mut [f32]) -> R) -> R {
        const STACK: usize = 32;
        if self.dim <= STACK {
            let mut buf = [0.0f32; STACK];
            f(&mut buf[..self.dim])
        } else {
            f(&mut vec![0.0f32; self.dim])
        }
    }

    /// The nearest row to `x` among those `keep` accepts: (row id, squared distance), or
    /// `None` when there is no such row.
    pub fn nearest_where(&self, x: &[f32], keep: impl Fn(u32) -> bool) -> Option<(u32, f32)> {
        if self.is_empty() {
            return None;
        }
        let mut best = (NONE, f32::INFINITY);
        self.with_offsets(|off| self.nearest_rec(0, 0.0, off, x, &keep, &mut best));
        (best.0 != NONE).then_some(best)
    }

    fn nearest_rec(
        &self,
        node: u32,
        rd: f32,
        off: &mut [f32],
        x: &[f32],
        keep: &impl Fn(u32) -> bool,
        best: &mut (u32, f32),
    ) {
        let nd = self.nodes[node as usize];
        if nd.left == NONE {
            self.scan_leaf(nd, x, |id, d| {
                if (d < best.1 || (d == best.1 && id < best.0)) && keep(id) {
                    *best = (id, d);
                }
            });
            return;
        }
        let k = nd.dim as usize;
        let diff = x[k] - nd.split;
        let (near, far) = if diff <= 0.0 {
            (nd.left, nd.right)
        } else {
            (nd.right, nd.left)
        };
        self.nearest_rec(near, rd, off, x, keep, best);
        let old = off[k];
        let rd_far = rd - old * old + diff * diff;
        if rd_far <= loose(best.1) {
            off[k] = diff;
            self.nearest_rec(far, rd_far, off, x, keep, best);
            off[k] = old;
        }
    }

    /// The nearest row to `x` within squared distance `r2` (inclusive), as [`Self::nearest`]
    /// would answer when its answer is that near, else `None`. The bound prunes from the
    /// start, so a query with nothing near ends after a few cells.
    pub fn nearest_within(&self, x: &[f32], r2: f32) -> Option<(u32, f32)> {
        if self.is_empty() || r2.is_nan() {
            return None;
        }
        let mut best = (NONE, r2);
        self.with_offsets(|off| self.nearest_rec(0, 0.0, off, x, &|_| true, &mut best));
        (best.0 != NONE).then_some(best)
    }

    /// The nearest row to `x` other than row `skip`.
    pub fn nearest_except(&self, x: &[f32], skip: u32) -> Option<(u32, f32)> {
        self.nearest_where(x, |id| id != skip)
    }

    /// The nearest row to `x`: (row id, squared distance); `None` for an empty tree.
    pub fn nearest(&self, x: &[f32]) -> Option<(u32, f32)> {
        self.nearest_where(x, |_| true)
    }

    /// Every row within squared distance `r2` of `x` (inclusive), as (row id, squared
    /// distance), in increasing row id.
    pub fn within(&self, x: &[f32], r2: f32, out: &mut Vec<(u32, f32)>) {
        self.within_unordered(x, r2, out);
        out.sort_unstable_by_key(|e| e.0);
    }

    /// [`Self::within`]'s rows in the order the search met them, for a caller that orders
    /// them itself.
    pub fn within_unordered(&self, x: &[f32], r2: f32, out: &mut Vec<(u32, f32)>) {
        out.clear();
        if self.is_empty() {
            return;
        }
        self.with_offsets(|off| self.within_rec(0, 0.0, off, x, r2, out));
    }

    fn within_rec(
        &self,
        node: u32,
        rd: f32,
        off: &mut [f32],
        x: &[f32],
        r2: f32,
        out: &mut Vec<(u32, f32)>,
    ) {
        let nd = self.nodes[node as usize];
        if nd.left == NONE {
            self.scan_leaf(nd, x, |id, d| {
                if d <= r2 {
                    out.push((id, d));
                }
            });
            return;
        }
        let k = nd.dim as usize;
        let diff = x[k] - nd.split;
        let (near, far) = if diff <= 0.0 {
            (nd.left, nd.right)
        } else {
            (nd.right, nd.left)
        };
        self.within_rec(near, rd, off, x, r2, out);
        let old = off[k];
        let rd_far = rd - old * old + diff * diff;
        if rd_far <= loose(r2) {
            off[k] = diff;
            self.within_rec(far, rd_far, off, x, r2, out);
            off[k] = old;
        }
    }

    /// The largest squared distance from `x` to any row, or `floor` when no row is farther
    /// than `floor` (so a running maximum can be passed in to prune with).
    pub fn farthest_at_least(&self, x: &[f32], floor: f32) -> f32 {
        let mut best = floor;
        if self.is_empty() {
            return best;
        }
        let mut stack: Vec<(u32, f32)> = Vec::with_capacity(64);
        stack.push((0, self.box_max(0, x)));
        while let Some((node, bound)) = stack.pop() {
            if loose(bound) < best {
                continue;
            }
            let nd = self.nodes[node as usize];
            if nd.left == NONE {
                self.scan_leaf(nd, x, |_, d| best = best.max(d));
                continue;
            }
            let (bl, br) = (self.box_max(nd.left, x), self.box_max(nd.right, x));
            if bl >= br {
                stack.push((nd.right, br));
                stack.push((nd.left, bl));
            } else {
                stack.push((nd.left, bl));
                stack.push((nd.right, br));
            }
        }
        best
    }
}

/// Rows scanned one by one before they are put in a tree.
const LOOSE: usize = 32;

/// One static tree of a [`DriftIndex`] over some of its rows.
#[derive(Debug, Clone)]
struct Level {
    tree: KdTree,
    /// Row id of each tree row.
    ids: Vec<usize>,
    /// Largest drift of a live (not stale) row of this level since it was built.
    max_drift: f32,
}

/// Exact nearest-row search over rows that move and grow, for the follow stage's centres.
///
/// Rows live in a few static [`KdTree`]s of decreasing size (the logarithmic method: new rows
/// are gathered `LOOSE` at a time, and a new tree absorbs every smaller one, so a row is
/// rebuilt O(log n) times) or in a short list of loose rows that every query scans. A row that
/// moves is searched at its old position in its tree, with its drift (the distance moved
/// since that tree was built) bounding the error: a tree's answer by old positions gives an
/// upper bound r on the true nearest distance, and a row that moved by at most Δ (the tree's
/// largest drift) can only be nearer if its old position lies within r + Δ of the query, so a
/// radius search for r + Δ (with a relative slack against rounding) and an exact distance for
/// each hit settle it. A row that drifts more than `max_drift` leaves its tree's bound and
/// becomes loose. So every answer is the one a scan of all current rows in index order gives
/// (the same squared distances, ties to the lower id), at the cost of a few tree searches and
/// a short scan.
#[derive(Debug, Clone)]
pub struct DriftIndex {
    dim: usize,
    /// Current rows.
    cur: Vec<f32>,
    /// Each row's position when its tree was built.
    old: Vec<f32>,
    /// The level holding each row (`NONE` when loose); a stale row stays in its level's tree
    /// but is skipped there.
    level_of: Vec<u32>,
    stale: Vec<bool>,
    levels: Vec<Level>,
    loose: Vec<usize>,
    max_drift: f32,
}

impl DriftIndex {
    /// An index over `rows` (stride `dim ≥ 1`) as they are; a row that moves farther than
    /// `max_drift` from where its tree holds it is scanned instead.
    pub fn new(rows: &[f32], dim: usize, max_drift: f32) -> DriftIndex {
        DriftIndex::with_tree(KdTree::new(rows, dim), rows, max_drift)
    }

    /// The same, reusing a tree already built over `rows`.
    pub fn with_tree(tree: KdTree, rows: &[f32], max_drift: f32) -> DriftIndex {
        let dim = tree.dim();
        let n = tree.len();
        assert_eq!(n * dim, rows.len(), "the tree is over other rows");
        let mut levels = Vec::new();
        if n > 0 {
            levels.push(Level {
                tree,
                ids: (0..n).collect(),
                max_drift: 0.0,
            });
        }
        DriftIndex {
            dim,
            cur: rows.to_vec(),
            old: rows.to_vec(),
            level_of: vec![0; n],
            stale: vec![false; n],
            levels,
            loose: Vec::new(),
            max_drift,
        }
    }

    pub fn len(&self) -> usize {
        self.cur.len() / self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.cur.is_empty()
    }

    /// The current position of row `id`.
    pub fn row(&self, id: usize) -> &[f32] {
        &self.cur[id * self.dim..(id + 1) * self.dim]
    }

    /// Adds a row (its id is the previous length).
    pub fn push(&mut self, x: &[f32]) {
        self.cur.extend_from_slice(x);
        self.old.extend_from_slice(x);
        self.level_of.push(NONE);
        self.stale.push(false);
        self.loose.push(self.len() - 1);
        if self.loose.len() >= LOOSE {
            self.flush();
        }
    }

    /// Moves row `id` to `x`.
    pub fn update(&mut self, id: usize, x: &[f32]) {
        let d = self.dim;
        self.cur[id * d..(id + 1) * d].copy_from_slice(x);
        let l = self.level_of[id];
        if l == NONE || self.stale[id] {
            return;
        }
        let drift = d2(x, &self.old[id * d..(id + 1) * d]).sqrt();
        if drift > self.max_drift {
            self.stale[id] = true;
            self.loose.push(id);
            if self.loose.len() >= LOOSE {
                self.flush();
            }
        } else {
            let lv = &mut self.levels[l as usize];
            lv.max_drift = lv.max_drift.max(drift);
        }
    }

    /// Puts the loose rows into a new tree, with every level not more than twice its size.
    fn flush(&mut self) {
        let d = self.dim;
        let mut ids: Vec<usize> = std::mem::take(&mut self.loose);
        while let Some(last) = self.levels.last() {
            if last.ids.len() > 2 * ids.len() {
                break;
            }
            let l = (self.levels.len() - 1) as u32;
            let lv = self.levels.pop().expect("a last level");
            ids.extend(lv.ids.into_iter().filter(|&i| self.holds(l, i)));
        }
        ids.sort_unstable();
        ids.dedup();
        let level = self.levels.len() as u32;
        let mut rows = Vec::with_capacity(ids.len() * d);
        for &i in &ids {
            rows.extend_from_slice(&self.cur[i * d..(i + 1) * d]);
            self.old[i * d..(i + 1) * d].copy_from_slice(&self.cur[i * d..(i + 1) * d]);
            self.level_of[i] = level;
            self.stale[i] = false;
        }
        self.levels.push(Level {
            tree: KdTree::new(&rows, d),
            ids,
            max_drift: 0.0,
        });
    }

    /// Whether level `l`'s tree holds row `i` where its bound covers it (a row that went
    /// loose or moved to a newer level stays in the old tree, skipped).
    fn holds(&self, l: u32, i: usize) -> bool {
        self.level_of[i] == l && !self.stale[i]
    }

    /// The nearest current row to `x`: (id, squared distance), ties to the lower id.
    pub fn nearest(&self, x: &[f32]) -> Option<(usize, f32)> {
        fn offer(best: &mut (usize, f32), id: usize, d: f32) {
            if d < best.1 || (d == best.1 && id < best.0) {
                *best = (id, d);
            }
        }
        let mut best = (usize::MAX, f32::INFINITY);
        for &id in &self.loose {
            offer(&mut best, id, d2(x, self.row(id)));
        }
        let mut hits = Vec::new();
        for (l, lv) in self.levels.iter().enumerate() {
            let l = l as u32;
            let live = |local: u32| self.holds(l, lv.ids[local as usize]);
            let Some((c0, d0)) = lv.tree.nearest_where(x, live) else {
                continue;
            };
            let id0 = lv.ids[c0 as usize];
            if lv.max_drift == 0.0 {
                // Every live row of this level is where the tree holds it.
                offer(&mut best, id0, d0);
                continue;
            }
            offer(&mut best, id0, d2(x, self.row(id0)));
            let r = best.1.sqrt() + lv.max_drift;
            let r2 = (r * (1.0 + 1e-4)).powi(2) + f32::MIN_POSITIVE;
            lv.tree.within(x, r2, &mut hits);
            for &(local, _) in &hits {
                let id = lv.ids[local as usize];
                if self.holds(l, id) {
                    offer(&mut best, id, d2(x, self.row(id)));
                }
            }
        }
        (best.0 != usize::MAX).then_some(best)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_rows(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // Clustered, with very unequal spreads per dimension, and some exact duplicates.
        let mut rows = Vec::with_capacity(n * dim);
        for i in 0..n {
            if i % 17 == 5 && i > 0 {
                let j = rng.random_range(0..i);
                let copy: Vec<f32> = rows[j * dim..(j + 1) * dim].to_vec();
                rows.extend(copy);
                continue;
            }
            let c = (i % 7) as f32;
            for d in 0..dim {
                let scale = 0.05 * (d + 1) as f32;
                rows.push(c * (d % 3) as f32 + scale * (rng.random::<f32>() - 0.5));
            }
        }
        rows
    }

    fn brute_nearest(rows: &[f32], dim: usize, x: &[f32], skip: Option<u32>) -> (u32, f32) {
        let mut best = (NONE, f32::INFINITY);
        for (i, r) in rows.chunks_exact(dim).enumerate() {
            if Some(i as u32) == skip {
                continue;
            }
            let d = super::super::dist2(x, r);
            if d < best.1 {
                best = (i as u32, d);
            }
        }
        best
    }

    #[test]
    fn kdtree_answers_equal_a_scan_in_index_order() {
        for &(n, dim) in &[
            (1usize, 3usize),
            (15, 4),
            (700, 9),
            (2000, 5),
            (300, 19),
            (200, 40),
            // Large enough for the parallel build of the top levels.
            (3 * PARALLEL_BUILD, 3),
        ] {
            let rows = random_rows(n, dim, n as u64 + dim as u64);
            let tree = KdTree::new(&rows, dim);
            assert_eq!(tree.len(), n);
            let queries = random_rows(200, dim, 99);
            let mut out = Vec::new();
            for (qi, x) in queries
                .chunks_exact(dim)
                .chain(rows.chunks_exact(dim).take(50))
                .enumerate()
            {
                let want = brute_nearest(&rows, dim, x, None);
                assert_eq!(tree.nearest(x), Some(want), "n {n} dim {dim} query {qi}");
                // Bounded: the same answer when it lies within the bound (the bound exactly
                // at its distance included), nothing when it does not.
                for r2 in [want.1, want.1 * 1.5 + 1e-3, want.1 * 0.5] {
                    let expect = (want.1 <= r2).then_some(want);
                    assert_eq!(tree.nearest_within(x, r2), expect, "r2 {r2} query {qi}");
                }
                assert_eq!(tree.nearest_within(x, f32::INFINITY), Some(want));
                let skip = (qi % n) as u32;
                let want = brute_nearest(&rows, dim, x, Some(skip));
                let got = tree.nearest_except(x, skip);
                if n == 1 {
                    assert_eq!(got, None);
                } else {
                    assert_eq!(got, Some(want));
                }
                let r2 = want.1.max(0.01) * 4.0;
                tree.within_unordered(x, r2, &mut out);
                out.sort_unstable_by_key(|e| e.0);
                let mut sorted = out.clone();
                tree.within(x, r2, &mut out);
                assert_eq!(out, sorted);
                sorted.dedup_by_key(|e| e.0);
                assert_eq!(sorted.len(), out.len(), "a row met twice");
                let expect: Vec<(u32, f32)> = rows
                    .chunks_exact(dim)
                    .enumerate()
                    .map(|(i, r)| (i as u32, super::super::dist2(x, r)))
                    .filter(|e| e.1 <= r2)
                    .collect();
                assert_eq!(out, expect);
                let far = rows
                    .chunks_exact(dim)
                    .map(|r| super::super::dist2(x, r))
                    .fold(0.0f32, f32::max);
                assert_eq!(tree.farthest_at_least(x, 0.0), far);
                assert_eq!(tree.farthest_at_least(x, far * 2.0), far * 2.0);
            }
        }
    }

    #[test]
    fn drift_index_answers_equal_a_scan_while_rows_move_and_grow() {
        let dim = 6;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let start = random_rows(300, dim, 8);
        let mut rows = start.clone();
        let mut idx = DriftIndex::new(&start, dim, 0.3);
        let queries = random_rows(400, dim, 9);
        for (step, x) in queries.chunks_exact(dim).enumerate() {
            match step % 3 {
                0 => {
                    // Move a row by a random step, sometimes far.
                    let id = rng.random_range(0..idx.len());
                    let scale = if step % 30 == 0 { 2.0 } else { 0.05 };
                    let moved: Vec<f32> = rows[id * dim..(id + 1) * dim]
                        .iter()
                        .map(|v| v + scale * (rng.random::<f32>() - 0.5))
                        .collect();
                    rows[id * dim..(id + 1) * dim].copy_from_slice(&moved);
                    idx.update(id, &moved);
                }
                1 => {
                    let new: Vec<f32> = x.iter().map(|v| v + 0.01).collect();
                    rows.extend_from_slice(&new);
                    idx.push(&new);
                }
                _ => {}
            }
            assert_eq!(idx.len() * dim, rows.len());
            let want = brute_nearest(&rows, dim, x, None);
            assert_eq!(
                idx.nearest(x),
                Some((want.0 as usize, want.1)),
                "step {step}"
            );
        }
        assert_eq!(DriftIndex::new(&[], dim, 1.0).nearest(&[0.0; 6]), None);
    }

    #[test]
    fn kdtree_on_an_empty_table_finds_nothing() {
        let tree = KdTree::new(&[], 4);
        assert!(tree.is_empty());
        assert_eq!(tree.nearest(&[0.0; 4]), None);
        assert_eq!(tree.nearest_within(&[0.0; 4], 1.0), None);
        let mut out = vec![(1, 1.0)];
        tree.within(&[0.0; 4], 1.0, &mut out);
        assert!(out.is_empty());
        assert_eq!(tree.farthest_at_least(&[0.0; 4], 3.0), 3.0);
    }
}

//! A uniform grid over 3-D points for fixed-radius searches (FPFH's neighbour lists).
//!
//! Points are bucketed by cubic cells and sorted by cell key (x, y, z packed high to low), so
//! the three cells along z of one (x, y) column are one contiguous run; a query visits the
//! 27 cells around its own with nine binary searches. Every point within one cell edge of a
//! query lies in those cells, so a radius search with radius ≤ the edge is complete.

use rayon::prelude::*;

use super::fpfh::{CELL_MAX, voxel_cell, voxel_key};

/// Points bucketed by cubic cells of a fixed edge.
#[derive(Debug, Clone)]
pub struct CellGrid {
    lo: [f32; 3],
    cell: f32,
    /// Point indices sorted by cell key.
    order: Vec<u32>,
    /// Occupied cell keys, increasing.
    keys: Vec<u64>,
    /// `order[starts[c]..starts[c + 1]]` are the points of cell `keys[c]`.
    starts: Vec<u32>,
}

impl CellGrid {
    /// Cells of edge `radius` (a hair more, so that a neighbour exactly at the radius can
    /// never round into a cell two away).
    pub fn new(points: &[[f32; 3]], radius: f32) -> CellGrid {
        let cell = radius * (1.0 + 1e-4);
        let lo = points
            .iter()
            .fold([f32::INFINITY; 3], |l, p| [0, 1, 2].map(|a| l[a].min(p[a])));
        // One cell of margin below, so that every point's lower neighbours have keys.
        let lo = lo.map(|v| v - cell);
        let mut keyed: Vec<(u64, u32)> = points
            .par_iter()
            .enumerate()
            .map(|(i, &p)| (voxel_key(p, lo, cell), i as u32))
            .collect();
        keyed.par_sort_unstable();
        let mut keys = Vec::new();
        let mut starts = Vec::new();
        for (k, &(key, _)) in keyed.iter().enumerate() {
            if keys.last() != Some(&key) {
                keys.push(key);
                starts.push(k as u32);
            }
        }
        starts.push(keyed.len() as u32);
        CellGrid {
            lo,
            cell,
            order: keyed.into_iter().map(|(_, i)| i).collect(),
            keys,
            starts,
        }
    }

    /// The radius every search is complete within.
    #[cfg(test)]
    pub fn reach(&self) -> f32 {
        self.cell / (1.0 + 1e-4)
    }

    /// Occupied cells.
    #[cfg(test)]
    pub fn occupied(&self) -> usize {
        self.keys.len()
    }

    /// Calls `f` with every point in the 27 cells around `p`'s cell.
    pub fn for_each_near(&self, p: [f32; 3], mut f: impl FnMut(u32)) {
        let [cx, cy, cz] = voxel_cell(p, self.lo, self.cell);
        for x in cx.saturating_sub(1)..=(cx + 1).min(CELL_MAX) {
            for y in cy.saturating_sub(1)..=(cy + 1).min(CELL_MAX) {
                let first = (x << 42) | (y << 21) | cz.saturating_sub(1);
                let last = (x << 42) | (y << 21) | (cz + 1).min(CELL_MAX);
                let mut k = self.keys.partition_point(|&key| key < first);
                while k < self.keys.len() && self.keys[k] <= last {
                    let (s, e) = (self.starts[k] as usize, self.starts[k + 1] as usize);
                    self.order[s..e].iter().for_each(|&j| f(j));
                    k += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::fpfh::d2;
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn grid_radius_search_sees_every_point_within_its_reach() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        // A dense patch and a sparse one, and a duplicate point.
        let mut pts: Vec<[f32; 3]> = (0..3000)
            .map(|_| [rng.random::<f32>(), rng.random::<f32>(), 0.0])
            .collect();
        pts.extend((0..60).map(|_| {
            [
                5.0 + 4.0 * rng.random::<f32>(),
                4.0 * rng.random::<f32>(),
                1.0,
            ]
        }));
        pts.push(pts[10]);
        let grid = CellGrid::new(&pts, 0.05);
        assert!(grid.reach() < 0.05 * 1.0001 && grid.reach() >= 0.05 * 0.9999);
        let r2 = grid.reach() * grid.reach();
        let mut hits = 0;
        for (i, &p) in pts.iter().enumerate().step_by(7) {
            let mut near = Vec::new();
            grid.for_each_near(p, |j| {
                if d2(p, pts[j as usize]) <= r2 {
                    near.push(j);
                }
            });
            near.sort_unstable();
            let want: Vec<u32> = (0..pts.len() as u32)
                .filter(|&j| d2(p, pts[j as usize]) <= r2)
                .collect();
            assert_eq!(near, want, "point {i}");
            hits += want.len();
        }
        assert!(
            hits > 3000,
            "{hits} neighbours in all: the searches were not trivial"
        );
        assert!(grid.occupied() > 100);
    }
}

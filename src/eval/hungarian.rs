//! Optimal assignment (the Hungarian method, Kuhn–Munkres with potentials, O(n²m)) for
//! rectangular cost matrices.
//!
//! Invariants: the returned assignment matches every row to a distinct column when
//! `rows <= cols` (and every column to a distinct row otherwise), and its total cost is minimal
//! among all such matchings; costs must be finite.

/// Minimum-cost matching of a `rows × cols` matrix given row-major. Returns, per row, the
/// matched column, or `None` for rows left over when there are more rows than columns.
pub fn min_cost_assignment(cost: &[f64], rows: usize, cols: usize) -> Vec<Option<usize>> {
    assert_eq!(cost.len(), rows * cols, "cost matrix must be rows × cols");
    if rows == 0 || cols == 0 {
        return vec![None; rows];
    }
    if rows > cols {
        // Solve the transpose and invert the matching.
        let t: Vec<f64> = (0..cols * rows)
            .map(|k| cost[(k % rows) * cols + k / rows])
            .collect();
        let by_col = min_cost_assignment(&t, cols, rows);
        let mut out = vec![None; rows];
        for (c, r) in by_col.into_iter().enumerate() {
            if let Some(r) = r {
                out[r] = Some(c);
            }
        }
        return out;
    }
    // rows <= cols. 1-based arrays with a virtual column 0 (the classic e-maxx formulation).
    let (n, m) = (rows, cols);
    let inf = f64::INFINITY;
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; m + 1];
    let mut p = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![inf; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = inf;
            let mut j1 = 0;
            for j in 1..=m {
                if !used[j] {
                    let cur = cost[(i0 - 1) * m + (j - 1)] - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; n];
    for j in 1..=m {
        if p[j] != 0 {
            out[p[j] - 1] = Some(j - 1);
        }
    }
    out
}

/// Maximum-total-score matching (e.g. IoU): the same as [`min_cost_assignment`] on `-score`.
pub fn max_score_assignment(score: &[f64], rows: usize, cols: usize) -> Vec<Option<usize>> {
    let neg: Vec<f64> = score.iter().map(|s| -s).collect();
    min_cost_assignment(&neg, rows, cols)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn total(cost: &[f64], cols: usize, a: &[Option<usize>]) -> f64 {
        a.iter()
            .enumerate()
            .filter_map(|(r, c)| c.map(|c| cost[r * cols + c]))
            .sum()
    }

    /// Exhaustive minimum over injective maps from the smaller side.
    fn brute(cost: &[f64], rows: usize, cols: usize) -> f64 {
        fn rec(
            cost: &[f64],
            rows: usize,
            cols: usize,
            r: usize,
            used: &mut Vec<bool>,
            acc: f64,
            best: &mut f64,
        ) {
            if r == rows {
                *best = best.min(acc);
                return;
            }
            let free = used.iter().filter(|u| !**u).count();
            // With more rows than columns, a row may stay unmatched only if rows remain to fill.
            if rows - r > free {
                rec(cost, rows, cols, r + 1, used, acc, best);
            }
            for c in 0..cols {
                if !used[c] {
                    used[c] = true;
                    rec(
                        cost,
                        rows,
                        cols,
                        r + 1,
                        used,
                        acc + cost[r * cols + c],
                        best,
                    );
                    used[c] = false;
                }
            }
        }
        let mut best = f64::INFINITY;
        rec(cost, rows, cols, 0, &mut vec![false; cols], 0.0, &mut best);
        best
    }

    #[test]
    fn min_cost_assignment_solves_textbook_case() {
        let cost = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        let a = min_cost_assignment(&cost, 3, 3);
        assert_eq!(a, vec![Some(1), Some(0), Some(2)]);
        assert_eq!(total(&cost, 3, &a), 5.0);
    }

    #[test]
    fn min_cost_assignment_matches_brute_force_on_random_matrices() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..200 {
            let rows = rng.random_range(1..6);
            let cols = rng.random_range(1..6);
            let cost: Vec<f64> = (0..rows * cols)
                .map(|_| rng.random_range(-5.0..5.0))
                .collect();
            let a = min_cost_assignment(&cost, rows, cols);
            let matched: Vec<usize> = a.iter().flatten().copied().collect();
            assert_eq!(matched.len(), rows.min(cols));
            let mut d = matched.clone();
            d.sort();
            d.dedup();
            assert_eq!(d.len(), matched.len(), "columns used twice");
            assert!((total(&cost, cols, &a) - brute(&cost, rows, cols)).abs() < 1e-9);
        }
    }

    #[test]
    fn max_score_assignment_prefers_high_scores() {
        let s = [0.9, 0.1, 0.2, 0.8];
        assert_eq!(max_score_assignment(&s, 2, 2), vec![Some(0), Some(1)]);
        assert_eq!(max_score_assignment(&[], 0, 3), Vec::<Option<usize>>::new());
        assert_eq!(max_score_assignment(&[], 2, 0), vec![None, None]);
    }
}

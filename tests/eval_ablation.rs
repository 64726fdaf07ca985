//! `gaussiangraph eval clusters`: the ablation table in one command, end to end on the `tiny`
//! synthetic scene (RGB phase from the surface splats, feature phase, twelve clustering rows),
//! the reuse of its `features.ply`, and its refusals of bad flags.

mod common;

use std::process::{Command, Output};

fn eval_clusters(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gaussiangraph"))
        .args(["eval", "clusters"])
        .args(args)
        .output()
        .expect("binary runs")
}

/// The JSON rows of stdout (one per method).
fn rows(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).expect("a JSON row"))
        .collect()
}

#[test]
fn eval_clusters_trains_clusters_and_scores_every_method() {
    if common::splat::gpu().is_none() {
        return;
    }
    let (dir, synth) = common::eval::synth_tiny(4);
    let out_dir = tempfile::tempdir().unwrap();
    let gt = dir.path().to_str().unwrap();
    let out = eval_clusters(&[
        "--gt",
        gt,
        "--out",
        out_dir.path().to_str().unwrap(),
        "--downscale",
        "2",
        "--rgb-iterations",
        "30",
        "--feature-iterations",
        "40",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("30 RGB + 40 feature iterations"),
        "{stderr}"
    );
    let r = rows(&out);
    let methods: Vec<&str> = r.iter().map(|v| v["method"].as_str().unwrap()).collect();
    assert_eq!(methods.len(), 12, "{methods:?}");
    assert!(methods[0].starts_with("k-means"));
    assert!(methods[5].ends_with("+ merge") && methods[6].ends_with("+ merge"));
    assert_eq!(methods[7], "Control-Follow, defaults without consensus");
    assert_eq!(methods[11], "Control-Follow, defaults");
    // The consensus rows relabel the k-means, public-code and defaults rows' clusterings:
    // labels only move to labels that exist, or clusters join, so never more clusters than
    // before.
    // (The defaults' consensus starts from their clusters before the merge, which is not a
    // row; it is checked below.)
    for (with, without) in [(8, 0), (9, 3), (10, 4)] {
        assert!(methods[with].ends_with("+ consensus"), "{methods:?}");
        let (a, b) = (
            r[with]["n_clusters"].as_u64().unwrap(),
            r[without]["n_clusters"].as_u64().unwrap(),
        );
        assert!(
            a <= b,
            "{}: {a} clusters, {}: {b}",
            methods[with],
            methods[without]
        );
    }
    let n_objects = synth.scene.objects.len() as u64;
    let n_gt = r[0]["n_gt"].as_u64().unwrap();
    assert!(
        n_gt > 1 && n_gt <= n_objects,
        "{n_gt} GT objects scored of {n_objects}"
    );
    for v in &r {
        let miou = v["miou"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&miou), "{v}");
        assert_eq!(v["n_gt"].as_u64().unwrap(), n_gt, "{v}");
        // The RGB phase does not densify: one Gaussian per sparse point.
        assert_eq!(
            v["n_gaussians"].as_u64().unwrap(),
            synth.sparse_points as u64
        );
        assert!(v["n_scored"].as_u64().unwrap() > 0);
    }
    // Scores that mean something: the consensus stage (2D masks voting on the clusters they
    // see) recovers the tiny room's objects from any of its four starting clusterings, where
    // the clusterings alone score 0.02-0.25. Training on lavapipe is not bit-reproducible, so
    // the floor leaves room for its spread: six runs each of this command on tiny rooms 3, 4
    // and 5 (`gaussiangraph eval clusters --gt DIR --downscale 2 --rgb-iterations 30
    // --feature-iterations 40`) scored the four consensus rows 0.77-0.85 on room 4 (the one
    // tested), 0.67-0.80 on room 5 and 0.49-0.92 on room 3, where the merge of these briefly
    // trained features joins everything into 2-5 clusters and the defaults' consensus (which
    // starts from the clusters before the merge) ends at 0.49-0.63. Each consensus row clears
    // 0.6 and beats the row it relabels.
    for (with, without) in [(8, 0), (9, 3), (10, 4), (11, 7)] {
        let (a, b) = (
            r[with]["miou"].as_f64().unwrap(),
            r[without]["miou"].as_f64().unwrap(),
        );
        assert!(a >= 0.6, "{}: mIoU {a:.3}", methods[with]);
        assert!(
            a > b,
            "{}: {a:.3} vs {}: {b:.3}",
            methods[with],
            methods[without]
        );
    }
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("| method | instance mIoU |"), "{table}");

    // The written features re-cluster to the same table without training.
    let ply = out_dir.path().join("features.ply");
    assert!(ply.exists() && out_dir.path().join("features.grad_norm.npy").exists());
    let again = eval_clusters(&["--gt", gt, "--gaussians", ply.to_str().unwrap()]);
    assert!(again.status.success());
    let r2 = rows(&again);
    for (a, b) in r.iter().zip(&r2) {
        assert_eq!(a["method"], b["method"]);
        assert_eq!(a["miou"], b["miou"], "{a} / {b}");
    }
}

#[test]
fn eval_clusters_refuses_bad_flags_before_training() {
    let (dir, _) = common::eval::synth_tiny(4);
    let gt = dir.path().to_str().unwrap();
    let out_dir = tempfile::tempdir().unwrap();
    let out_path = out_dir.path().join("run");
    for (flags, needle) in [
        (vec!["--splat-opacity", "1.5"], "--splat-opacity"),
        (vec!["--splat-scale", "0"], "--splat-scale"),
        (vec!["--splat-flatness", "2"], "--splat-flatness"),
        (vec!["--feature-iterations", "1"], "--feature-iterations"),
        (vec!["--rgb-init", "mesh"], "--rgb-init"),
        (vec!["--feature-dim", "17"], "--feature-dim"),
    ] {
        let mut args = vec!["--gt", gt, "--out", out_path.to_str().unwrap()];
        args.extend(flags.iter().copied());
        let out = eval_clusters(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flags:?} was accepted");
        assert!(stderr.contains(needle), "{flags:?}: {stderr}");
        // Refused before any work: no training progress, no table, nothing written.
        assert!(!stderr.contains("training on"), "{flags:?}: {stderr}");
        assert!(rows(&out).is_empty(), "{flags:?}");
        assert!(!out_path.exists(), "{flags:?} wrote {}", out_path.display());
    }
    // Refused by the training configuration's check, which needs an adapter to be reached.
    if common::splat::gpu().is_some() {
        let out = eval_clusters(&[
            "--gt",
            gt,
            "--instance",
            r#"{"rescale": {"probability": 2}}"#,
        ]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(
            stderr.contains("rescale") && stderr.contains("probability"),
            "{stderr}"
        );
    }
}

//! `gaussiangraph cluster PLY`: the offline CLI over the job's function, on a file of two
//! well separated objects with distinct instance features; its refusals; and the consensus
//! stage over a daemon scene folder (`--scene`) built by hand with the exact oracle's masks.

mod common;

use std::process::Command;

use gaussiangraph::scene::GaussianCloud;
use rand::{Rng, SeedableRng};

fn two_objects(n: usize) -> GaussianCloud {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let mut c = GaussianCloud {
        positions: Vec::new(),
        normals: Vec::new(),
        sh_dc: Vec::new(),
        sh_rest: Vec::new(),
        sh_degree: 0,
        opacity_logits: Vec::new(),
        log_scales: Vec::new(),
        rotations: Vec::new(),
        feature_dim: 6,
        features: Vec::new(),
        cluster_ids: Vec::new(),
    };
    for i in 0..n {
        let obj = i % 2;
        let centre = if obj == 0 {
            [0.0, 0.0, 0.0]
        } else {
            [3.0, 0.0, 0.0]
        };
        c.positions
            .push(centre.map(|v| v + rng.random_range(-0.5f32..0.5)));
        c.normals.push([0.0; 3]);
        c.sh_dc.push([0.5; 3]);
        c.opacity_logits.push(1.0);
        c.log_scales.push([-4.0; 3]);
        c.rotations.push([1.0, 0.0, 0.0, 0.0]);
        for k in 0..6 {
            let base = if k == obj { 1.0 } else { 0.0 };
            c.features.push(base + rng.random_range(-0.05f32..0.05));
        }
    }
    c
}

/// `gaussiangraph cluster ARGS…`.
fn cluster(args: &[&std::ffi::OsStr]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_gaussiangraph"))
        .arg("cluster")
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn cluster_cli_labels_two_objects_and_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("objects.ply");
    let cloud = two_objects(2000);
    std::fs::write(&input, gaussiangraph::scene::write_ply(&cloud)).unwrap();
    let out = dir.path().join("clustered.ply");
    let run = cluster(&[input.as_os_str(), "--out".as_ref(), out.as_os_str()]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let stats: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(stats["n_gaussians"], 2000);
    let labelled =
        gaussiangraph::scene::read_ply(&std::fs::read(&out).unwrap(), "clustered.ply").unwrap();
    assert_eq!(labelled.cluster_ids.len(), 2000);
    // Every Gaussian of one object shares a label, and the two objects differ.
    let (a, b) = (labelled.cluster_ids[0], labelled.cluster_ids[1]);
    assert_ne!(a, b);
    for (i, &l) in labelled.cluster_ids.iter().enumerate() {
        assert_eq!(l, if i % 2 == 0 { a } else { b }, "Gaussian {i}");
    }
    assert_eq!(
        labelled.positions, cloud.positions,
        "the rest of the file is unchanged"
    );

    // A typo in the config, a missing statistic file, and a file without features.
    let fail = |args: &[&std::ffi::OsStr]| {
        let r = cluster(args);
        assert!(!r.status.success());
        String::from_utf8_lossy(&r.stderr).to_string()
    };
    let err = fail(&[
        input.as_os_str(),
        "--config".as_ref(),
        r#"{"follw": {}}"#.as_ref(),
    ]);
    assert!(err.contains("follw"), "{err}");
    let err = fail(&[
        input.as_os_str(),
        "--grad-norm".as_ref(),
        "nope.npy".as_ref(),
    ]);
    assert!(err.contains("nope.npy"), "{err}");
    let plain = dir.path().join("plain.ply");
    let mut no_feat = cloud.clone();
    no_feat.feature_dim = 0;
    no_feat.features.clear();
    std::fs::write(&plain, gaussiangraph::scene::write_ply(&no_feat)).unwrap();
    // Without instance features the default (`features = "auto"`) clusters on colour, and
    // `"instance"` refuses the file.
    let plain_out = dir.path().join("plain-clustered.ply");
    let r = cluster(&[plain.as_os_str(), "--out".as_ref(), plain_out.as_os_str()]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let on_colour: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(on_colour["n_gaussians"], 2000, "{on_colour}");
    let labelled =
        gaussiangraph::scene::read_ply(&std::fs::read(&plain_out).unwrap(), "plain.ply").unwrap();
    assert_eq!(labelled.cluster_ids.len(), 2000);
    let err = fail(&[
        plain.as_os_str(),
        "--config".as_ref(),
        r#"{"features": "instance"}"#.as_ref(),
    ]);
    assert!(err.contains("feature"), "{err}");
    // --scene: a folder without images, one without perception results, and consensus off.
    let scene = dir.path().join("scene");
    let err = fail(&[input.as_os_str(), "--scene".as_ref(), scene.as_os_str()]);
    assert!(err.contains("input"), "{err}");
    let opts =
        gaussiangraph::eval::synth::SynthOptions::new("tiny", 1, scene.join("input")).unwrap();
    gaussiangraph::eval::synth::synthesize(&opts).expect("synthesis");
    let err = fail(&[input.as_os_str(), "--scene".as_ref(), scene.as_os_str()]);
    assert!(err.contains("perception/index.json"), "{err}");
    let err = fail(&[
        input.as_os_str(),
        "--scene".as_ref(),
        scene.as_os_str(),
        "--public-code".as_ref(),
    ]);
    assert!(err.contains("consensus stage is disabled"), "{err}");
}

/// A daemon scene folder by hand: the tiny synthetic room as `input/`, the exact oracle's
/// masks cached and indexed under `perception/` as the `perceive` job writes them.
fn oracle_scene(root: &std::path::Path) -> gaussiangraph::scene::Dataset {
    use gaussiangraph::perceive::PerceptionSource;
    let input = root.join("input");
    let opts = gaussiangraph::eval::synth::SynthOptions::new("tiny", 2, &input).unwrap();
    gaussiangraph::eval::synth::synthesize(&opts).expect("synthesis");
    let ds = gaussiangraph::scene::load_dataset(&input, &Default::default()).unwrap();
    let oracle = gaussiangraph::eval::oracle::Oracle::from_dir(
        &input,
        &gaussiangraph::perceive::masks::ConstantEmbedder,
        gaussiangraph::eval::oracle::OracleNoise::none(),
        0,
    )
    .unwrap();
    let cache = root.join("perception").join("cache");
    let mut images = Vec::new();
    for (i, v) in ds.views.iter().enumerate() {
        let bytes = std::fs::read(ds.image_path(v)).unwrap();
        let p = oracle.perceive(&v.name, &bytes).unwrap();
        let key = format!("view{i}");
        gaussiangraph::perceive::pipeline::save_cached(&cache, &key, &p).unwrap();
        images.push(gaussiangraph::jobs::perceive::IndexEntry {
            image: v.name.clone(),
            path: format!("perception/cache/{key}.json"),
            key,
        });
    }
    let index = gaussiangraph::jobs::perceive::PerceptionIndex {
        source: "oracle".into(),
        fingerprint: "test".into(),
        images,
    };
    std::fs::write(
        root.join("perception").join("index.json"),
        serde_json::to_vec(&index).unwrap(),
    )
    .unwrap();
    ds
}

#[test]
fn cluster_cli_runs_the_consensus_stage_over_a_scene_folder() {
    if common::splat::gpu().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    let ds = oracle_scene(&scene);
    // Opaque splats on the scene's surface points, all with one feature plus noise: the
    // features say nothing, so what the masks say decides.
    let mut cloud = gaussiangraph::eval::ablation::surface_splats(&ds.points, 0.5, 0.95, 1.0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    cloud.feature_dim = 2;
    cloud.features = (0..2 * cloud.len()).map(|_| rng.random::<f32>()).collect();
    let ply = dir.path().join("splats.ply");
    std::fs::write(&ply, gaussiangraph::scene::write_ply(&cloud)).unwrap();
    let out = dir.path().join("out.ply");
    let r = cluster(&[
        ply.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--scene".as_ref(),
        scene.as_os_str(),
    ]);
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{stderr}");
    let stats: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(
        stats["consensus_views"].as_u64().unwrap(),
        ds.views.len() as u64,
        "{stats}"
    );
    let n = cloud.len() as u64;
    assert!(stats["consensus_seen"].as_u64().unwrap() > n / 2, "{stats}");
    // Consensus never splits: it ends with at most the clusters it started from, which under
    // the default preset are those before the merge.
    assert!(
        stats["n_after_consensus"].as_u64().unwrap() <= stats["n_after_refine"].as_u64().unwrap(),
        "{stats}"
    );
    let labelled =
        gaussiangraph::scene::read_ply(&std::fs::read(&out).unwrap(), "out.ply").unwrap();
    assert_eq!(labelled.cluster_ids.len() as u64, n);
}

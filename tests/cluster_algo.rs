//! The clustering stage end to end: `cluster()` on synthetic rooms and blobs with known
//! objects, scored with the evaluation module's instance mIoU; output invariants; thread-count
//! independence; malformed input and config.

use gaussiangraph::cluster::{
    BirchConfig, ClusterConfig, ClusterError, ClusterInput, Clustering, FollowMode, GlobalStep,
    KmeansConfig, MergeConfig, Method, Sampling, cluster,
};
use gaussiangraph::eval::metrics::instance_quality;
use gaussiangraph::eval::synth::cloud::{FeatureNoise, SyntheticCloud, blobs, room_cloud};

fn miou(cloud: &SyntheticCloud, out: &Clustering) -> f64 {
    instance_quality(&cloud.object, &out.labels, None)
        .unwrap()
        .miou
}

fn cfg(method: Method, sampling: Sampling) -> ClusterConfig {
    ClusterConfig {
        method,
        sampling,
        ..ClusterConfig::default()
    }
}

fn check_invariants(input: &ClusterInput<'_>, out: &Clustering) {
    assert_eq!(out.labels.len(), input.len());
    let k = out.clusters.len();
    let mut size = vec![0usize; k];
    for (i, &l) in out.labels.iter().enumerate() {
        assert!((l as usize) < k, "label {l} of {k}");
        size[l as usize] += 1;
        let c = &out.clusters[l as usize];
        let p = input.positions[i];
        for (a, &v) in p.iter().enumerate() {
            assert!(
                c.bbox_min[a] <= v && v <= c.bbox_max[a],
                "point {i} outside its box"
            );
        }
    }
    for (i, c) in out.clusters.iter().enumerate() {
        assert_eq!(c.id as usize, i);
        assert_eq!(c.size, size[i]);
        assert!(c.size > 0);
        assert_eq!(c.centre_feature.len(), input.feature_dim);
        if i > 0 {
            assert!(out.clusters[i - 1].size >= c.size, "sorted by size");
        }
    }
    assert_eq!(out.stats.n_gaussians, input.len());
}

#[test]
fn control_follow_fpfh_on_the_room_reaches_high_instance_miou() {
    let cloud = room_cloud("room", 80_000, 0, &FeatureNoise::default()).unwrap();
    let out = cluster(&cloud.input(), &cfg(Method::ControlFollow, Sampling::Fpfh)).unwrap();
    check_invariants(&cloud.input(), &out);
    let m = miou(&cloud, &out);
    assert!(m >= 0.9, "mIoU {m}, {} clusters", out.clusters.len());
    let s = &out.stats;
    assert_eq!(s.n_control, 5000);
    assert!(
        s.n_stable < cloud.positions.len(),
        "grad norms select a subset"
    );
    assert!(s.n_initial_clusters >= 1 && s.n_subclusters >= s.n_initial_clusters);
}

#[test]
fn control_follow_fps_on_the_room_reaches_high_instance_miou() {
    let cloud = room_cloud("room", 80_000, 1, &FeatureNoise::default()).unwrap();
    let out = cluster(&cloud.input(), &cfg(Method::ControlFollow, Sampling::Fps)).unwrap();
    check_invariants(&cloud.input(), &out);
    let m = miou(&cloud, &out);
    assert!(m >= 0.9, "mIoU {m}, {} clusters", out.clusters.len());
}

#[test]
fn control_follow_beats_the_kmeans_baseline_by_four_points() {
    let cloud = room_cloud("room", 60_000, 2, &FeatureNoise::default()).unwrap();
    let cf = miou(
        &cloud,
        &cluster(&cloud.input(), &cfg(Method::ControlFollow, Sampling::Fpfh)).unwrap(),
    );
    let km_out = cluster(&cloud.input(), &cfg(Method::Kmeans, Sampling::Fpfh)).unwrap();
    check_invariants(&cloud.input(), &km_out);
    let km = miou(&cloud, &km_out);
    assert!(cf >= km + 0.04, "Control-Follow {cf} vs k-means {km}");
}

#[test]
fn merge_joins_the_pieces_of_an_over_segmented_room() {
    // No global step and a small BIRCH threshold: every large surface comes out of the follow
    // stage in many pieces. The merge stage must join pieces that touch and share one feature
    // distribution, and leave distinct objects apart.
    let cloud = room_cloud("room", 40_000, 3, &FeatureNoise::default()).unwrap();
    let split = ClusterConfig {
        birch: BirchConfig {
            global: GlobalStep::None,
            threshold_scale: 0.25,
            ..BirchConfig::default()
        },
        // The paper's base has the merge stage off; the default preset's has it on.
        ..ClusterConfig::paper()
    };
    let before = cluster(&cloud.input(), &split).unwrap();
    let merged_cfg = ClusterConfig {
        merge: MergeConfig {
            enabled: true,
            ..MergeConfig::default()
        },
        ..split
    };
    let after = cluster(&cloud.input(), &merged_cfg).unwrap();
    check_invariants(&cloud.input(), &after);
    let (m0, m1) = (miou(&cloud, &before), miou(&cloud, &after));
    assert!(
        before.clusters.len() > 2 * cloud.n_objects,
        "the split config over-segments: {} clusters for {} objects",
        before.clusters.len(),
        cloud.n_objects
    );
    assert!(
        after.clusters.len() < before.clusters.len(),
        "{} → {}",
        before.clusters.len(),
        after.clusters.len()
    );
    assert_eq!(after.stats.n_after_merge, after.clusters.len());
    assert!(m1 >= m0 + 0.1 && m1 >= 0.85, "mIoU {m0} → {m1}");
}

#[test]
fn control_follow_on_clean_blobs_finds_every_blob() {
    let noise = FeatureNoise {
        unstable_fraction: 0.0,
        ..FeatureNoise::default()
    };
    let cloud = blobs(20_000, 6, 3.0, 0.3, 5, &noise);
    let input = ClusterInput {
        grad_norm: None,
        ..cloud.input()
    };
    for sampling in [Sampling::Fpfh, Sampling::Fps] {
        let out = cluster(&input, &cfg(Method::ControlFollow, sampling)).unwrap();
        check_invariants(&input, &out);
        let m = miou(&cloud, &out);
        assert!(
            m >= 0.95,
            "{sampling:?}: mIoU {m}, {} clusters",
            out.clusters.len()
        );
        assert_eq!(out.stats.n_stable, 20_000, "no grad norms: all stable");
    }
}

#[test]
fn birch_subcluster_bound_coarsens_the_threshold_on_noisy_features() {
    // Features that are mostly noise shatter BIRCH; the bound raises T until it holds, and
    // leaves a room whose subclusters fit under it alone.
    let noisy = FeatureNoise {
        sigma: 0.3,
        unstable_fraction: 0.0,
        ..FeatureNoise::default()
    };
    let cloud = room_cloud("room", 30_000, 1, &noisy).unwrap();
    let unbounded = ClusterConfig {
        birch: BirchConfig {
            max_subclusters: None,
            ..ClusterConfig::default().birch
        },
        ..ClusterConfig::default()
    };
    let free = cluster(&cloud.input(), &unbounded).unwrap();
    assert_eq!(free.stats.n_birch_runs, 1);
    let cap = free.stats.n_subclusters / 4;
    assert!(
        cap >= 8,
        "{} subclusters unbounded",
        free.stats.n_subclusters
    );
    let bounded = ClusterConfig {
        birch: BirchConfig {
            max_subclusters: Some(cap),
            ..ClusterConfig::default().birch
        },
        ..ClusterConfig::default()
    };
    let out = cluster(&cloud.input(), &bounded).unwrap();
    check_invariants(&cloud.input(), &out);
    assert!(
        out.stats.n_subclusters <= cap,
        "{} > {cap}",
        out.stats.n_subclusters
    );
    assert!(out.stats.n_birch_runs > 1);
    // Each run raised T by a quarter.
    let ratio = out.stats.birch_threshold / free.stats.birch_threshold;
    let expect = 1.25f32.powi(out.stats.n_birch_runs as i32 - 1);
    assert!((ratio / expect - 1.0).abs() < 1e-4, "{ratio} vs {expect}");

    // Clean features: the default's bound does not act.
    let clean = room_cloud("room", 30_000, 1, &FeatureNoise::default()).unwrap();
    let out = cluster(&clean.input(), &ClusterConfig::default()).unwrap();
    assert_eq!(out.stats.n_birch_runs, 1);
    let same = cluster(&clean.input(), &unbounded).unwrap();
    assert_eq!(out.labels, same.labels);
}

#[test]
fn refine_separates_touching_objects_by_feature() {
    // Two blobs at the same place with different features, and a feature weight so small that
    // G is all geometry: BIRCH and the follow stage see one object, refine must split it.
    let noise = FeatureNoise {
        unstable_fraction: 0.0,
        ..FeatureNoise::default()
    };
    let cloud = blobs(10_000, 2, 0.0, 0.5, 8, &noise);
    // The paper's base: its global step makes the two blobs one cluster before refine (the
    // default preset keeps BIRCH's subclusters apart and merges them later).
    let mut c = ClusterConfig {
        feature_weight: Some(1e-3),
        ..ClusterConfig::paper()
    };
    c.refine.enabled = false;
    let merged = cluster(&cloud.input(), &c).unwrap();
    assert_eq!(merged.clusters.len(), 1);
    assert!(miou(&cloud, &merged) < 0.7);
    c.refine.enabled = true;
    let out = cluster(&cloud.input(), &c).unwrap();
    assert_eq!(out.clusters.len(), 2);
    assert!(miou(&cloud, &out) >= 0.98, "{}", miou(&cloud, &out));
}

#[test]
fn kmeans_baseline_on_separable_blobs() {
    let noise = FeatureNoise {
        unstable_fraction: 0.0,
        ..FeatureNoise::default()
    };
    let cloud = blobs(12_000, 4, 10.0, 0.3, 6, &noise);
    let c = ClusterConfig {
        method: Method::Kmeans,
        kmeans: KmeansConfig {
            k_coarse: 4,
            k_fine: 1,
            ..KmeansConfig::default()
        },
        ..ClusterConfig::default()
    };
    let out = cluster(&cloud.input(), &c).unwrap();
    check_invariants(&cloud.input(), &out);
    assert_eq!(out.clusters.len(), 4);
    assert!(miou(&cloud, &out) >= 0.99);
}

#[test]
fn public_code_normalised_follow_runs_and_labels_everything() {
    let cloud = room_cloud("tiny", 20_000, 3, &FeatureNoise::default()).unwrap();
    let c = ClusterConfig::public_code();
    assert_eq!(c.follow.mode, FollowMode::Normalised);
    let out = cluster(&cloud.input(), &c).unwrap();
    check_invariants(&cloud.input(), &out);
}

#[test]
fn cluster_result_does_not_depend_on_the_thread_count() {
    let cloud = room_cloud("tiny", 30_000, 4, &FeatureNoise::default()).unwrap();
    for (m, s) in [
        (Method::ControlFollow, Sampling::Fpfh),
        (Method::ControlFollow, Sampling::Fps),
        (Method::Kmeans, Sampling::Fpfh),
    ] {
        let c = cfg(m, s);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| cluster(&cloud.input(), &c).unwrap());
        let three = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap()
            .install(|| cluster(&cloud.input(), &c).unwrap());
        assert_eq!(one.labels, three.labels, "{m:?} {s:?}");
        assert_eq!(one.clusters, three.clusters);
    }
}

#[test]
fn cluster_refuses_malformed_input() {
    let pos = vec![[0.0f32, 0.0, 0.0]; 4];
    let feat = vec![0.5f32; 8];
    let c = ClusterConfig::default();
    let input =
        |positions: &'static [[f32; 3]], features: &'static [f32], dim, grad| ClusterInput {
            positions,
            features,
            feature_dim: dim,
            grad_norm: grad,
        };
    let pos: &'static [[f32; 3]] = Box::leak(pos.into_boxed_slice());
    let feat: &'static [f32] = Box::leak(feat.into_boxed_slice());
    assert_eq!(
        cluster(&input(&[], &[], 2, None), &c).unwrap_err(),
        ClusterError::Empty
    );
    assert_eq!(
        cluster(&input(pos, feat, 0, None), &c).unwrap_err(),
        ClusterError::ZeroFeatureDim
    );
    let e = cluster(&input(pos, &feat[..7], 2, None), &c).unwrap_err();
    assert_eq!(
        e,
        ClusterError::FeatureLength {
            got: 7,
            n: 4,
            dim: 2,
            expected: 8
        }
    );
    assert!(e.to_string().contains("feature_dim 2"));
    let mut bad_pos = pos.to_vec();
    bad_pos[2][1] = f32::NAN;
    let bad_pos: &'static [[f32; 3]] = Box::leak(bad_pos.into_boxed_slice());
    assert_eq!(
        cluster(&input(bad_pos, feat, 2, None), &c).unwrap_err(),
        ClusterError::NonFinite {
            what: "position",
            index: 2
        }
    );
    let mut bad_f = feat.to_vec();
    bad_f[7] = f32::INFINITY;
    let bad_f: &'static [f32] = Box::leak(bad_f.into_boxed_slice());
    assert_eq!(
        cluster(&input(pos, bad_f, 2, None), &c).unwrap_err(),
        ClusterError::NonFinite {
            what: "instance feature",
            index: 3
        }
    );
    assert_eq!(
        cluster(&input(pos, feat, 2, Some(&[0.1, 0.2, 0.3])), &c).unwrap_err(),
        ClusterError::GradLength { got: 3, n: 4 }
    );
    assert_eq!(
        cluster(&input(pos, feat, 2, Some(&[0.1, -0.2, 0.3, 0.0])), &c).unwrap_err(),
        ClusterError::NegativeGrad { index: 1 }
    );
    assert!(matches!(
        cluster(&input(pos, feat, 2, Some(&[0.1, f32::NAN, 0.3, 0.0])), &c).unwrap_err(),
        ClusterError::NonFinite {
            what: "grad_norm",
            index: 1
        }
    ));
}

#[test]
fn cluster_handles_degenerate_but_valid_input() {
    // One Gaussian; identical Gaussians; all features equal.
    for n in [1usize, 2, 50] {
        let pos = vec![[1.0f32, 2.0, 3.0]; n];
        let feat = vec![0.25f32; n * 3];
        let input = ClusterInput {
            positions: &pos,
            features: &feat,
            feature_dim: 3,
            grad_norm: None,
        };
        for m in [Method::ControlFollow, Method::Kmeans] {
            for s in [Sampling::Fpfh, Sampling::Fps] {
                let out = cluster(&input, &cfg(m, s)).unwrap();
                check_invariants(&input, &out);
                assert_eq!(out.clusters.len(), 1, "n={n} {m:?} {s:?}");
            }
        }
    }
}

#[test]
fn cluster_config_refuses_unknown_keys_and_bad_values() {
    let ok: ClusterConfig = toml::from_str(
        "method = \"kmeans\"\nsampling = \"fps\"\n[birch]\nbranching_factor = 50\n[follow]\nmode = \"normalised\"\n",
    )
    .unwrap();
    assert_eq!(ok.method, Method::Kmeans);
    assert_eq!(ok.birch.branching_factor, 50);
    assert_eq!(
        ok.birch.global_scale,
        ClusterConfig::default().birch.global_scale
    );
    let e = toml::from_str::<ClusterConfig>("[birch]\nbranchin_factor = 50\n").unwrap_err();
    assert!(e.to_string().contains("branchin_factor"), "{e}");
    assert!(toml::from_str::<ClusterConfig>("sampling = \"random\"\n").is_err());
    let round: ClusterConfig =
        serde_json::from_str(&serde_json::to_string(&ClusterConfig::public_code()).unwrap())
            .unwrap();
    assert_eq!(round, ClusterConfig::public_code());

    let pos = [[0.0f32; 3]; 2];
    let feat = [0.0f32; 2];
    let input = ClusterInput {
        positions: &pos,
        features: &feat,
        feature_dim: 1,
        grad_norm: None,
    };
    let mut bad = ClusterConfig::default();
    bad.birch.branching_factor = 1;
    let e = cluster(&input, &bad).unwrap_err();
    assert!(
        matches!(
            e,
            ClusterError::Config {
                field: "birch.branching_factor",
                ..
            }
        ),
        "{e}"
    );
    let mut bad = ClusterConfig::default();
    bad.birch.max_subclusters = Some(0);
    assert!(matches!(
        cluster(&input, &bad).unwrap_err(),
        ClusterError::Config {
            field: "birch.max_subclusters",
            ..
        }
    ));
    let mut bad = ClusterConfig::default();
    bad.stable.quantile = 0.0;
    assert!(matches!(
        cluster(&input, &bad).unwrap_err(),
        ClusterError::Config {
            field: "stable.quantile",
            ..
        }
    ));
    let bad = ClusterConfig {
        feature_weight: Some(f32::NAN),
        ..ClusterConfig::default()
    };
    assert!(matches!(
        cluster(&input, &bad).unwrap_err(),
        ClusterError::Config {
            field: "feature_weight",
            ..
        }
    ));
}

#[test]
fn cluster_presets_are_a_base_that_other_keys_override() {
    use gaussiangraph::cluster::ClusterPreset;
    // A preset alone gives its config; keys beside it are laid over it, section by section.
    let paper: ClusterConfig = toml::from_str("preset = \"paper\"\n").unwrap();
    assert_eq!(paper, ClusterConfig::paper());
    let public: ClusterConfig =
        toml::from_str("preset = \"public_code\"\nseed = 7\n[follow]\nchunk = 500\n").unwrap();
    assert_eq!(public.preset, ClusterPreset::PublicCode);
    assert_eq!(public.seed, 7);
    assert_eq!(public.follow.chunk, 500);
    assert_eq!(
        public.follow.mode,
        FollowMode::Normalised,
        "the preset's, kept"
    );
    assert_eq!(public.fpfh, ClusterConfig::public_code().fpfh);
    let none: ClusterConfig = toml::from_str("").unwrap();
    assert_eq!(none, ClusterConfig::default());
    let e = toml::from_str::<ClusterConfig>("preset = \"papr\"\n").unwrap_err();
    assert!(e.to_string().contains("papr"), "{e}");
    // A config serialises as its preset and what differs from it, and reads back equal, in
    // JSON and in TOML (where an unset option has no spelling).
    for c in [
        ClusterConfig::default(),
        ClusterConfig::paper(),
        public.clone(),
        ClusterConfig {
            feature_weight: None,
            ..ClusterConfig::public_code()
        },
    ] {
        let j = serde_json::to_value(&c).unwrap();
        assert!(j.get("preset").is_some(), "{j}");
        let back: ClusterConfig = serde_json::from_value(j.clone()).unwrap();
        assert_eq!(back, c, "{j}");
        let t = toml::to_string(&c).unwrap();
        if c.feature_weight.is_some() || c.preset != ClusterPreset::PublicCode {
            let back: ClusterConfig = toml::from_str(&t).unwrap();
            assert_eq!(back, c, "{t}");
        }
    }
    let j = serde_json::to_value(&public).unwrap();
    assert_eq!(
        j,
        serde_json::json!({"preset": "public_code", "seed": 7, "follow": {"chunk": 500}})
    );
    // Job params over the daemon's section: a preset in the params replaces the base, and
    // what the section set on its own stays set.
    use gaussiangraph::cluster::cloud::merge_config;
    let daemon: ClusterConfig = toml::from_str(
        "[follow]
chunk = 500
",
    )
    .unwrap();
    let job = merge_config(&daemon, &serde_json::json!({"preset": "paper"})).unwrap();
    assert_eq!(
        job,
        ClusterConfig {
            follow: gaussiangraph::cluster::FollowConfig {
                chunk: 500,
                ..ClusterConfig::paper().follow
            },
            ..ClusterConfig::paper()
        }
    );
    let job = merge_config(&daemon, &serde_json::json!({"sampling": "fps"})).unwrap();
    assert_eq!(job.preset, ClusterPreset::Default);
    assert_eq!((job.sampling, job.follow.chunk), (Sampling::Fps, 500));
    let e = merge_config(&daemon, &serde_json::json!({"preset": 3})).unwrap_err();
    assert!(e.contains("preset"), "{e}");
}

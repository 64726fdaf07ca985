//! `gaussiangraph demo` end to end: the binary generates the `room`, starts its daemon
//! in-process (real SQLite, REST on 127.0.0.1:0, a real wgpu device — lavapipe here), runs the
//! pipeline with the oracle perception and the real MiniLM encoder, asks its queries and
//! writes its renders. Small settings (see `ARGS`) keep it within a few minutes on 2 cores.
//!
//! Checked: the answers are printed, the PNGs are written and decode, and the evaluation
//! table's figures reach the floors below. Without a GPU adapter or MiniLM the test skips
//! loudly (and fails under `CI=true`).

mod common;

use std::process::Command;

/// Smaller than the demo's defaults (128×96, 20 views, 600 iterations).
const ARGS: &[&str] = &[
    "--width",
    "96",
    "--height",
    "72",
    "--views",
    "12",
    "--iterations",
    "300",
    "--show",
    "3",
];

/// Floors of the evaluation figures at `ARGS`. Measured once at these settings: segmentation
/// mIoU 0.379 (42 queries), grounding A@0.25 0.284 (81 expressions); training on lavapipe is
/// not bit-reproducible, so the floors leave a margin. The demo's defaults score higher
/// (0.520 and 0.457 in the run docs/demo.md shows).
const SEGMENTATION_MIOU_FLOOR: f64 = 0.25;
const GROUNDING_A25_FLOOR: f64 = 0.2;

/// The value column of the table row `| metric | over | value | n |`.
fn figure(stdout: &str, metric: &str, over: &str) -> Option<f64> {
    stdout.lines().find_map(|l| {
        let cells: Vec<&str> = l.split('|').map(str::trim).collect();
        (cells.len() >= 5 && cells[1] == metric && cells[2] == over)
            .then(|| cells[3].parse().ok())
            .flatten()
    })
}

#[test]
fn demo_runs_the_room_through_the_pipeline_and_scores_its_answers() {
    if gaussiangraph::jobs::gpu_count() == 0 {
        common::skip::<()>("no wgpu adapter", "install mesa-vulkan-drivers (lavapipe)");
        return;
    }
    let Some(model_dir) = common::perceive::model_dir() else {
        return;
    };
    let out = tempfile::tempdir().unwrap();
    let renders = out.path().join("renders");
    let t = std::time::Instant::now();
    let run = Command::new(env!("CARGO_BIN_EXE_gaussiangraph"))
        .arg("demo")
        .arg("--out")
        .arg(&renders)
        .arg("--model-dir")
        .arg(&model_dir)
        .args(ARGS)
        .output()
        .expect("the demo binary runs");
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    eprintln!(
        "demo took {:.1} s\n--- stdout\n{stdout}\n--- stderr\n{stderr}",
        t.elapsed().as_secs_f64()
    );
    assert!(run.status.success(), "demo failed: {}", run.status);

    // Each stage's end is said once on stderr (no terminal: a line per stage, no bars).
    for stage in ["ingest", "perceive", "reconstruct", "cluster", "graph"] {
        let lines: Vec<&str> = stderr
            .lines()
            .filter(|l| l.split_whitespace().any(|w| w == stage))
            .collect();
        assert_eq!(lines.len(), 1, "{stage}: {lines:?}");
        assert!(lines[0].contains("succeeded"), "{stage}: {lines:?}");
    }
    // The summary and the answers.
    assert!(stdout.contains("## Scene graph"), "{stdout}");
    let answers = |word: &str| {
        stdout
            .lines()
            .filter(|l| l.contains(" -> ") && l.ends_with(&format!(" {word}")))
            .count()
    };
    let printed = stdout
        .lines()
        .filter(|l| l.contains(" -> ") && (l.ends_with("right") || l.ends_with("WRONG")))
        .count();
    assert!(
        printed >= 6,
        "3 segmentation + 3 grounding answers: {stdout}"
    );
    assert!(answers("right") >= 1, "{stdout}");
    let renders_line = format!("renders: {}", renders.canonicalize().unwrap().display());
    assert!(stdout.contains(&renders_line), "{stdout}");

    // The renders: the scene and every shown answer, each a decodable PNG.
    let mut names: Vec<String> = std::fs::read_dir(&renders)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert!(
        names.iter().any(|n| n.starts_with("scene_view")),
        "{names:?}"
    );
    assert!(names.iter().any(|n| n.starts_with("segment_")), "{names:?}");
    assert!(names.iter().any(|n| n.starts_with("ground_")), "{names:?}");
    for n in &names {
        let img = image::open(renders.join(n)).unwrap_or_else(|e| panic!("{n}: {e}"));
        assert_eq!((img.width(), img.height()), (96, 72), "{n}");
    }

    // The evaluation table.
    let miou = figure(&stdout, "segmentation_miou", "all").expect("segmentation mIoU row");
    let a25 = figure(&stdout, "A@0.25", "spatial all").expect("grounding A@0.25 row");
    assert!(
        miou >= SEGMENTATION_MIOU_FLOOR,
        "segmentation mIoU {miou} < {SEGMENTATION_MIOU_FLOOR}"
    );
    assert!(
        a25 >= GROUNDING_A25_FLOOR,
        "grounding A@0.25 {a25} < {GROUNDING_A25_FLOOR}"
    );
}

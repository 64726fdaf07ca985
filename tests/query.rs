//! The query endpoints through a real daemon (SQLite file, REST and gRPC on 127.0.0.1:0):
//! segmentation, grounding (spatial, and the LLM path against the real SmolLM2 server and a
//! local fault server), the relations of a node, and every refusal.
//!
//! The scene is the synthetic `room` (seed 1) with its graph built exactly from the ground
//! truth (`eval::queries::gt_graph`, real MiniLM features) and a Gaussian cloud on its GT
//! surfaces whose clusters are the GT objects, stored through the store's own write.

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

use common::{TestDaemon, llm};
use gaussiangraph::api::grpc::pb;
use gaussiangraph::api::grpc::pb::query_service_client::QueryServiceClient;
use gaussiangraph::eval::queries::{gt_cloud, gt_graph, gt_without_render};
use gaussiangraph::eval::synth::gt::GroundTruth;
use gaussiangraph::graph::SceneGraph;
use gaussiangraph::perceive::config::TextModelConfig;
use gaussiangraph::query::LlmConfig;
use serde_json::{Value, json};

/// The common skip rule with this file's fix.
fn skip<T>(why: &str) -> Option<T> {
    common::skip(why, "run scripts/setup_models.sh and source its env.sh")
}

fn minilm_config() -> Option<TextModelConfig> {
    let ort =
        std::env::var_os("ORT_DYLIB_PATH").is_some_and(|p| std::path::Path::new(&p).is_file());
    let dir = std::env::var_os("GG_MODEL_DIR").map(std::path::PathBuf::from);
    match (ort, dir) {
        (true, Some(d)) if d.join("minilm/model.onnx").is_file() => Some(TextModelConfig {
            model: d.join("minilm/model.onnx"),
            tokenizer: d.join("minilm/tokenizer.json"),
            max_len: 128,
        }),
        _ => skip("MiniLM (GG_MODEL_DIR/minilm) or ONNX Runtime (ORT_DYLIB_PATH) is missing"),
    }
}

struct Room {
    gt: GroundTruth,
    graph: SceneGraph,
    ply: Vec<u8>,
    text: TextModelConfig,
}

fn room() -> Option<&'static Room> {
    static ROOM: OnceLock<Option<Room>> = OnceLock::new();
    ROOM.get_or_init(|| {
        let text = minilm_config()?;
        let enc = gaussiangraph::perceive::text::TextEncoder::load(&text.model, &text.tokenizer)
            .expect("MiniLM loads");
        let gt = gt_without_render("room", 1).expect("room ground truth");
        let graph = gt_graph(&gt, &enc).expect("GT graph");
        let ply = gaussiangraph::scene::write_ply(&gt_cloud(&gt, 20_000));
        Some(Room {
            gt,
            graph,
            ply,
            text,
        })
    })
    .as_ref()
}

/// A daemon with the MiniLM encoder and the room stored as a scene with its graph.
async fn daemon_with_room(
    room: &Room,
    mutate: impl FnOnce(&mut gaussiangraph::config::Settings),
) -> (TestDaemon, String) {
    let text = room.text.clone();
    let d = TestDaemon::start(move |s| {
        s.perceive.text = Some(text);
        mutate(s);
    })
    .await;
    let id = upload_room(&d, room).await;
    (d, id)
}

async fn upload_room(d: &TestDaemon, room: &Room) -> String {
    upload_with_graph(d, "room", room.ply.clone(), &room.graph).await
}

async fn upload_with_graph(d: &TestDaemon, name: &str, ply: Vec<u8>, graph: &SceneGraph) -> String {
    common::upload_with_graph(d, &d.http, name, ply, graph).await
}

async fn post(d: &TestDaemon, path: &str, body: Value) -> (u16, Value) {
    let r = d.http.post(d.url(path)).json(&body).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// POST `body` to scene `id`'s `segment` or `ground` endpoint.
async fn ask(d: &TestDaemon, id: &str, endpoint: &str, body: Value) -> (u16, Value) {
    post(d, &format!("/v1/scenes/{id}/{endpoint}"), body).await
}

/// A refusal: `status`, and an error message that names `needle`.
fn assert_refused(status: u16, body: &Value, want: u16, needle: &str) {
    assert_eq!(status, want, "{body}");
    let msg = body["error"]["message"].as_str().unwrap_or_default();
    assert!(msg.contains(needle), "{needle:?} not in {body}");
}

async fn get(d: &TestDaemon, path: &str) -> (u16, Value) {
    let r = d.http.get(d.url(path)).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// The spatial reasoner's answer on the room's graph, from the library directly (labels only,
/// no encoder).
fn spatial_answer(room: &Room, text: &str) -> Option<u64> {
    let g = gaussiangraph::query::QueryGraph::new(&room.graph);
    gaussiangraph::query::ground_spatial(
        &g,
        text,
        None,
        &gaussiangraph::query::Viewpoint::Auto,
        &gaussiangraph::query::QueryConfig::default(),
    )
    .unwrap()
    .node
    .map(|n| n.id as u64)
}

fn ids_of(gt: &GroundTruth, category: &str) -> Vec<u64> {
    let mut v: Vec<u64> = gt
        .objects
        .iter()
        .filter(|o| o.category == category)
        .map(|o| o.id as u64)
        .collect();
    v.sort_unstable();
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn segment_rest_and_grpc_select_every_instance_of_a_category() {
    let Some(room) = room() else { return };
    let (d, id) = daemon_with_room(room, |_| {}).await;
    let (status, body) = post(
        &d,
        &format!("/v1/scenes/{id}/segment"),
        json!({"text": "chair"}),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["encoder"], "minilm");
    assert_eq!(
        common::sorted_ids(&body["selected"]),
        ids_of(&room.gt, "chair"),
        "{body:#}"
    );
    let n: u64 = room
        .gt
        .objects
        .iter()
        .filter(|o| o.category == "chair")
        .map(|o| o.surface_points.len() as u64)
        .sum();
    assert_eq!(body["selected_gaussians"].as_u64(), Some(n));
    assert!(body["mask"].is_null());
    // Free text: a description finds the seats by meaning.
    let (status, body) = post(
        &d,
        &format!("/v1/scenes/{id}/segment"),
        json!({"text": "something to sit on", "mode": "cosine", "top_k": 3}),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    let top = body["nodes"][0]["label"].as_str().unwrap();
    assert!(["chair", "sofa"].contains(&top), "{body:#}");
    assert_eq!(body["nodes"].as_array().unwrap().len(), 3);
    // The same through gRPC.
    let mut q = QueryServiceClient::connect(d.grpc.clone()).await.unwrap();
    let r = q
        .segment(pb::SegmentRequest {
            scene_id: id.clone(),
            text: "chair".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let mut sel: Vec<u64> = r.selected.iter().map(|&x| x as u64).collect();
    sel.sort_unstable();
    assert_eq!(sel, ids_of(&room.gt, "chair"));
    assert_eq!(r.mode, "relevancy");
    assert!(r.mask_png.is_empty());
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn segment_mask_render_covers_the_selection_only_where_it_is_seen() {
    let Some(room) = room() else { return };
    if gaussiangraph::jobs::gpu_count() == 0 {
        assert!(
            !common::ci(),
            "CI=true and no GPU adapter for the mask render"
        );
        eprintln!("\n!!!!! SKIPPING mask render test: no GPU adapter !!!!!\n");
        return;
    }
    let (d, id) = daemon_with_room(room, |_| {}).await;
    let sofa = room
        .gt
        .objects
        .iter()
        .find(|o| o.category == "sofa")
        .unwrap();
    let c = sofa.obb.center;
    let look = |target: [f64; 3]| {
        json!({"text": "sofa", "render": {
            "eye": [room.gt.room_size[0] / 2.0, room.gt.room_size[1] / 2.0, 1.6],
            "target": target, "up": [0, 0, 1], "width": 160, "height": 120}})
    };
    let (status, body) = post(&d, &format!("/v1/scenes/{id}/segment"), look(c)).await;
    assert_eq!(status, 200, "{body}");
    let m = &body["mask"];
    let covered = m["covered_pixels"].as_u64().unwrap();
    assert!(covered > 100, "the sofa fills part of the view: {m}");
    use base64::Engine;
    let png = base64::engine::general_purpose::STANDARD
        .decode(m["png_base64"].as_str().unwrap())
        .unwrap();
    let img = image::load_from_memory(&png).unwrap().to_luma8();
    assert_eq!((img.width(), img.height()), (160, 120));
    assert_eq!(
        img.pixels().filter(|p| p.0[0] == 255).count() as u64,
        covered
    );
    // Looking the other way, the sofa's Gaussians cover nothing.
    let away = [
        2.0 * room.gt.room_size[0] / 2.0 - c[0],
        2.0 * room.gt.room_size[1] / 2.0 - c[1],
        c[2],
    ];
    let (_, body) = post(&d, &format!("/v1/scenes/{id}/segment"), look(away)).await;
    assert_eq!(
        body["mask"]["covered_pixels"].as_u64(),
        Some(0),
        "{}",
        body["mask"]
    );
    // A scene camera by index is refused for a scene without views, naming the field.
    let (status, body) = post(
        &d,
        &format!("/v1/scenes/{id}/segment"),
        json!({"text": "sofa", "render": {"view": 0}}),
    )
    .await;
    assert_eq!(status, 400, "{body}");
    assert!(
        body["error"]["message"].as_str().unwrap().contains("view"),
        "{body}"
    );
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ground_spatial_answers_the_generated_expressions_over_rest_and_grpc() {
    let Some(room) = room() else { return };
    let (d, id) = daemon_with_room(room, |_| {}).await;
    let mut right = 0;
    for e in &room.gt.expressions {
        let (status, body) = post(
            &d,
            &format!("/v1/scenes/{id}/ground"),
            json!({"text": e.utterance}),
        )
        .await;
        assert_eq!(status, 200, "{}: {body}", e.utterance);
        assert_eq!(body["path"], "spatial", "no [llm] configured");
        assert!(body["node"]["box"]["center"].is_array() && body["explanation"].is_string());
        right += (body["node"]["id"].as_u64() == Some(e.target as u64)) as usize;
    }
    let acc = right as f64 / room.gt.expressions.len() as f64;
    assert!(acc >= 0.9, "spatial accuracy on the GT graph {acc}");
    let e = &room.gt.expressions[0];
    let mut q = QueryServiceClient::connect(d.grpc.clone()).await.unwrap();
    let r = q
        .ground(pb::GroundRequest {
            scene_id: id.clone(),
            text: e.utterance.clone(),
            viewpoint: Some(pb::Viewpoint {
                kind: "room_centre".into(),
                ..Default::default()
            }),
            path: "spatial".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.path, "spatial");
    assert!(r.node.is_some() && !r.considered.is_empty());
    assert_eq!(r.llm_calls, 0);
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn relations_read_lists_neighbours_for_a_viewpoint() {
    let Some(room) = room() else { return };
    let (d, id) = daemon_with_room(room, |_| {}).await;
    let mug = room
        .gt
        .objects
        .iter()
        .find(|o| {
            o.category == "mug"
                && o.support
                    .as_ref()
                    .is_some_and(|s| room.gt.object(s.object).unwrap().category == "table")
        })
        .expect("a mug on a table");
    let table = mug.support.as_ref().unwrap().object;
    let (status, body) = get(
        &d,
        &format!(
            "/v1/scenes/{id}/nodes/{}/relations?viewpoint=room_centre&limit=5",
            mug.id
        ),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    let rels = body["relations"].as_array().unwrap();
    assert_eq!(rels.len(), 5);
    let d0 = rels[0]["distance"].as_f64().unwrap();
    assert!(rels.iter().all(|r| r["distance"].as_f64().unwrap() >= d0));
    let all = get(
        &d,
        &format!("/v1/scenes/{id}/nodes/{}/relations?limit=1000", mug.id),
    )
    .await
    .1;
    let on = all["relations"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["object"].as_u64() == Some(table as u64))
        .unwrap();
    assert!(
        on["predicates"].as_array().unwrap().contains(&json!("on")),
        "{on}"
    );
    assert!(
        body["edges"]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e["predicate"] == "on"),
        "{body}"
    );
    let mut q = QueryServiceClient::connect(d.grpc.clone()).await.unwrap();
    let r = q
        .node_relations(pb::NodeRelationsRequest {
            scene_id: id.clone(),
            node_id: mug.id,
            viewpoint: Some(pb::Viewpoint {
                kind: "camera".into(),
                eye: Some(pb::Vec3 {
                    x: 0.5,
                    y: 0.5,
                    z: 1.6,
                }),
                forward: Some(pb::Vec3 {
                    x: 1.0,
                    y: 1.0,
                    z: 0.0,
                }),
                view: 0,
            }),
            limit: 3,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.relations.len(), 3);
    assert!(r.relations.iter().all(|x| x.convention == "camera_axes"));
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_queries_answer_4xx_with_a_message_and_change_nothing() {
    let Some(room) = room() else { return };
    let (d, id) = daemon_with_room(room, |_| {}).await;
    let seg = format!("/v1/scenes/{id}/segment");
    let gnd = format!("/v1/scenes/{id}/ground");
    let long = "chair ".repeat(400);
    for (path, body, status, want) in [
        (&seg, json!({"text": ""}), 400, "text: empty"),
        (&seg, json!({"text": "   "}), 400, "text: empty"),
        (&seg, json!({"text": long}), 400, "characters"),
        (&seg, json!({"text": "chair", "top_k": 0}), 400, "top_k"),
        (&seg, json!({"text": "chair", "bogus": 1}), 400, "bogus"),
        (&seg, json!({"text": "chair", "mode": "magic"}), 400, "mode"),
        (
            &seg,
            json!({"text": "chair", "render": {"eye": [0, 0, 1]}}),
            400,
            "render.view",
        ),
        (
            &seg,
            json!({"text": "chair", "render": {"eye": [0, 0, 1], "target": [0, 0, 1]}}),
            400,
            "must differ",
        ),
        (&gnd, json!({"text": ""}), 400, "text: empty"),
        (&gnd, json!({"text": "the mug on"}), 400, "no anchor"),
        (
            &gnd,
            json!({"text": "the mug", "viewpoint": {"kind": "camera", "eye": [0, 0, 1], "forward": [0, 0, -1]}}),
            400,
            "viewpoint.forward",
        ),
        (
            &gnd,
            json!({"text": "the mug", "viewpoint": {"kind": "view", "index": 3}}),
            400,
            "out of range",
        ),
        (
            &gnd,
            json!({"text": "the mug", "viewpoint": {"kind": "sky"}}),
            400,
            "request body",
        ),
        (
            &gnd,
            json!({"text": "the mug", "path": "llm"}),
            409,
            "[llm]",
        ),
    ] {
        let (s, b) = post(&d, path, body.clone()).await;
        assert_eq!(s, status, "{body} → {b}");
        let msg = b["error"]["message"].as_str().unwrap_or_default();
        assert!(msg.contains(want), "{body}: {msg}");
    }
    let r = d
        .http
        .post(d.url(&seg))
        .header("content-type", "application/json")
        .body("{")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    // Unknown scene: 404; a scene without a graph: 409 naming the job to run.
    let (s, b) = post(&d, "/v1/scenes/nope/segment", json!({"text": "chair"})).await;
    assert_eq!(s, 404, "{b}");
    let plain = d
        .http
        .post(d.url("/v1/scenes?name=bare"))
        .header("content-type", "application/octet-stream")
        .body(room.ply.clone())
        .send()
        .await
        .unwrap()
        .json::<Value>()
        .await
        .unwrap()["scene"]["id"]
        .as_str()
        .unwrap()
        .to_string();
    for path in [
        format!("/v1/scenes/{plain}/segment"),
        format!("/v1/scenes/{plain}/ground"),
    ] {
        let (s, b) = post(&d, &path, json!({"text": "the chair"})).await;
        assert_refused(s, &b, 409, "`graph` job");
    }
    let (s, b) = get(&d, &format!("/v1/scenes/{id}/nodes/99999/relations")).await;
    assert_eq!(s, 404, "{b}");
    let (s, b) = get(&d, &format!("/v1/scenes/{id}/nodes/x/relations")).await;
    assert_eq!(s, 400, "{b}");
    let (s, b) = get(&d, &format!("/v1/scenes/{id}/nodes/5/relations?limit=0")).await;
    assert_eq!(s, 400, "{b}");
    // gRPC: the same refusals as status codes.
    let mut q = QueryServiceClient::connect(d.grpc.clone()).await.unwrap();
    let code =
        |r: Result<tonic::Response<pb::SegmentResponse>, tonic::Status>| r.unwrap_err().code();
    let seg_req = |scene: &str, text: &str| pb::SegmentRequest {
        scene_id: scene.into(),
        text: text.into(),
        ..Default::default()
    };
    assert_eq!(
        code(q.segment(seg_req(&id, "")).await),
        tonic::Code::InvalidArgument
    );
    assert_eq!(
        code(q.segment(seg_req("nope", "chair")).await),
        tonic::Code::NotFound
    );
    assert_eq!(
        code(q.segment(seg_req(&plain, "chair")).await),
        tonic::Code::FailedPrecondition
    );
    let e = q
        .ground(pb::GroundRequest {
            scene_id: id.clone(),
            text: "the mug".into(),
            viewpoint: Some(pb::Viewpoint {
                kind: "camera".into(),
                ..Default::default()
            }),
            path: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("viewpoint.eye"), "{e}");
    // Nothing changed: the graph answers as before.
    let (s, b) = post(&d, &seg, json!({"text": "chair"})).await;
    assert_eq!(
        (s, common::sorted_ids(&b["selected"])),
        (200, ids_of(&room.gt, "chair"))
    );
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scene_whose_encoder_is_not_configured_answers_409_but_grounds_by_labels() {
    let Some(room) = room() else { return };
    let d = TestDaemon::start(|_| {}).await;
    let id = upload_room(&d, room).await;
    let (s, b) = ask(&d, &id, "segment", json!({"text": "chair"})).await;
    assert_refused(s, &b, 409, "[perceive.text]");
    let e = &room.gt.expressions[0];
    let (s, b) = ask(&d, &id, "ground", json!({"text": e.utterance})).await;
    assert_eq!(s, 200, "{b}");
    assert_eq!(
        b["node"]["id"].as_u64(),
        spatial_answer(room, &e.utterance),
        "{b}"
    );
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clip_scene_queries_through_the_phrase_table() {
    // A CLIP scene whose node features are the real CLIP text features of three phrases.
    let table_path = common::data_dir().join("clip_text/text_features.json");
    let table = gaussiangraph::query::PhraseTable::load(&table_path).expect("phrase table");
    let mut g = room().map(|r| r.graph.clone()).unwrap_or_else(|| {
        let gt = gt_without_render("tiny", 1).unwrap();
        gt_graph(&gt, &Hash512).unwrap()
    });
    g.feature_space.encoder = "clip".into();
    g.feature_space.dim = 512;
    g.feature_space.perception_source = "import".into();
    let phrases = [
        "chair", "table", "sofa", "lamp", "box", "bowl", "books", "cabinet",
    ];
    for n in &mut g.nodes {
        let l = n.label.clone().unwrap_or_else(|| "floor".into());
        let key = phrases
            .iter()
            .find(|p| l.starts_with(&p[..p.len().min(4)]))
            .copied()
            .unwrap_or("wall");
        n.feature = table.get(key).unwrap().to_vec();
    }
    let d = TestDaemon::start(|s| s.query.clip_phrases = Some(table_path.clone())).await;
    let ply = room().map(|r| r.ply.clone()).unwrap_or_else(|| {
        gaussiangraph::scene::write_ply(&gt_cloud(&gt_without_render("tiny", 1).unwrap(), 2000))
    });
    let id = upload_with_graph(&d, "clip", ply, &g).await;
    let (s, b) = ask(&d, &id, "segment", json!({"text": "table"})).await;
    assert_eq!(s, 200, "{b}");
    assert_eq!(b["encoder"], "clip-phrases");
    let want: Vec<u64> = g
        .nodes
        .iter()
        .filter(|n| n.label.as_deref() == Some("table"))
        .map(|n| n.id as u64)
        .collect();
    assert_eq!(common::sorted_ids(&b["selected"]), want, "{b:#}");
    let (s, b) = ask(&d, &id, "segment", json!({"text": "a purple giraffe"})).await;
    assert_refused(s, &b, 409, "[perceive.clip]");
    d.stop().await;
}

/// A 512-d hashing embedder for the CLIP test when MiniLM is absent (features are replaced).
struct Hash512;

impl gaussiangraph::perceive::TextEmbedder for Hash512 {
    fn dim(&self) -> usize {
        512
    }
    fn embed(
        &self,
        texts: &[&str],
    ) -> Result<Vec<Vec<f32>>, gaussiangraph::perceive::PerceiveError> {
        Ok(texts
            .iter()
            .map(|t| {
                let mut v = vec![0f32; 512];
                v[t.len() % 512] = 1.0;
                v
            })
            .collect())
    }
}

// ---- The LLM path ----

fn llm_settings(base_url: &str, timeout_s: f64) -> LlmConfig {
    LlmConfig {
        base_url: base_url.into(),
        timeout_s,
        retries: 0,
        max_tokens: 64,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ground_llm_against_smollm2_answers_a_candidate_or_falls_back() {
    let Some(room) = room() else { return };
    let Some(server) = llm::shared() else { return };
    let url = server.base_url.clone();
    let (d, id) = daemon_with_room(room, move |s| s.llm = Some(llm_settings(&url, 120.0))).await;
    let targets: Vec<&gaussiangraph::eval::synth::relations::Expression> =
        room.gt.expressions.iter().take(3).collect();
    for e in targets {
        let (s, b) = ask(&d, &id, "ground", json!({"text": e.utterance})).await;
        assert_eq!(s, 200, "{b}");
        let trace = &b["llm"];
        assert!(trace["calls"].as_u64().unwrap() >= 1, "{b}");
        match b["path"].as_str().unwrap() {
            "llm" => {
                // An LLM answer is always one of the target candidates.
                let picked = b["node"]["id"].as_u64().unwrap();
                let cands: Vec<u64> = b["considered"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .filter(|c| c["role"] == "target")
                    .map(|c| c["id"].as_u64().unwrap())
                    .collect();
                assert!(cands.contains(&picked), "{b:#}");
                assert!(b["fallback_reason"].is_null());
            }
            "spatial" => assert!(b["fallback_reason"].is_string(), "{b:#}"),
            other => panic!("path {other}"),
        }
    }
    d.stop().await;
}

/// How the local fault server answers `/v1/chat/completions`.
#[derive(Clone, Copy)]
enum Fault {
    /// Never answers within the client's timeout.
    Slow,
    /// HTTP 200 with a body that is not JSON.
    JunkBody,
    /// Stage 1 right, then always an id that no node has.
    InventedIds,
    /// HTTP 500 every time.
    ServerError,
}

struct FaultServer {
    url: String,
    calls: Arc<AtomicUsize>,
}

async fn fault_server(fault: Fault) -> FaultServer {
    let calls = Arc::new(AtomicUsize::new(0));
    let c = calls.clone();
    let app = axum::Router::new().route(
        "/v1/chat/completions",
        axum::routing::post(move |axum::Json(body): axum::Json<Value>| {
            let c = c.clone();
            async move {
                let n = c.fetch_add(1, Ordering::SeqCst);
                let chat = |content: &str| {
                    axum::Json(json!({"choices": [{"message": {"role": "assistant", "content": content}}]}))
                        .into_response()
                };
                use axum::response::IntoResponse;
                let prompt = body["messages"][0]["content"].as_str().unwrap_or("").to_string();
                match fault {
                    Fault::Slow => {
                        // Never answers: the client's timeout must end the call.
                        std::future::pending::<()>().await;
                        chat("{}")
                    }
                    Fault::JunkBody => (axum::http::StatusCode::OK, "<<not json>>").into_response(),
                    Fault::ServerError => {
                        (axum::http::StatusCode::INTERNAL_SERVER_ERROR, "boom").into_response()
                    }
                    Fault::InventedIds => {
                        if n == 0 || prompt.contains("Name the category") {
                            chat(r#"{"target": "chair", "anchors": ["table"]}"#)
                        } else {
                            chat(r#"{"id": 424242, "explanation": "made up"}"#)
                        }
                    }
                }
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    FaultServer { url, calls }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ground_llm_faults_fall_back_to_the_spatial_answer() {
    let Some(room) = room() else { return };
    let e = room
        .gt
        .expressions
        .iter()
        .find(|e| e.anchor_categories.len() == 1 && e.target_category == "chair")
        .unwrap_or(&room.gt.expressions[0]);
    for (fault, want, calls) in [
        (Fault::Slow, "timed out", 1),
        (Fault::JunkBody, "not JSON", 1),
        (Fault::ServerError, "HTTP 500", 1),
        (Fault::InventedIds, "no valid target id after 3 answers", 4),
    ] {
        let f = fault_server(fault).await;
        let url = f.url.clone();
        let (d, id) = daemon_with_room(room, move |s| s.llm = Some(llm_settings(&url, 0.5))).await;
        let (s, b) = ask(&d, &id, "ground", json!({"text": e.utterance})).await;
        assert_eq!(s, 200, "an LLM fault is never an error: {b}");
        assert_eq!(b["path"], "spatial", "{b:#}");
        let reason = b["fallback_reason"].as_str().unwrap();
        assert!(reason.contains(want), "{reason}");
        assert_eq!(
            b["node"]["id"].as_u64(),
            spatial_answer(room, &e.utterance),
            "the spatial answer: {b:#}"
        );
        assert_eq!(f.calls.load(Ordering::SeqCst), calls, "{reason}");
        if matches!(fault, Fault::InventedIds) {
            assert_eq!(
                b["llm"]["refused_ids"],
                json!(["424242", "424242", "424242"])
            );
        }
        // `path: spatial` never asks the LLM.
        let before = f.calls.load(Ordering::SeqCst);
        let (s, b) = ask(
            &d,
            &id,
            "ground",
            json!({"text": e.utterance, "path": "spatial"}),
        )
        .await;
        assert_eq!((s, b["path"].as_str()), (200, Some("spatial")));
        assert_eq!(f.calls.load(Ordering::SeqCst), before);
        d.stop().await;
    }
}

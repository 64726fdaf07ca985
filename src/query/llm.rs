//! Grounding through an LLM behind any OpenAI-compatible `/v1/chat/completions` endpoint
//! (`[llm]`), the paper's two stages:
//!
//! 1. **Categories** (`prompts/ground_categories.md`): the LLM gets the sentence and the
//!    scene's categories (labels with counts) and names the target category and the anchor
//!    categories as JSON `{"target", "anchors"}`. Names are matched to the scene's labels
//!    like the spatial reasoner's noun phrases; a target the scene does not have is junk.
//! 2. **Selection** (`prompts/ground_select.md`): only the nodes of those categories (id,
//!    label, caption, box; at most `max_candidates`), the graph's kept edges among them, and
//!    the relations computed in code for the request's viewpoint (direction predicates,
//!    distance in scene units), one short line each, go to the LLM, which answers JSON
//!    `{"id", "explanation"}`. An id that is not a target candidate (invented, or an anchor)
//!    is refused and asked again (`prompts/ground_retry.md`, at most `id_retries` times).
//!
//! Both prompts end with the sentence: what comes before it (the scene's categories in stage 1)
//! is the same for every query of a scene, so a server that keeps the previous prompt's
//! evaluated prefix (llama.cpp does) evaluates only the sentence's tokens again.
//!
//! Timeouts, transport errors, junk answers and exhausted re-asks fall back to the spatial
//! reasoner, whose answer is returned with `path: spatial` and the reason; an LLM fault is
//! never an error of the request.
//!
//! Invariants: the LLM answer, when taken, is always a target candidate id; the prompts live in
//! `prompts/*.md` (compiled in), never in code strings; at most `1 + 1 + id_retries` chat
//! requests per grounding (each with the client's own transport retries).

use std::sync::Arc;

use futures::future::BoxFuture;
use serde_json::{Value, json};

use super::QueryError;
use super::config::QueryConfig;
use super::encoder::QueryEmbedder;
use super::index::QueryGraph;
use super::parse::{NounPhrase, parse};
use super::spatial::{Considered, Grounding, answer_node, ground_spatial, match_phrase};
use super::viewpoint::{Convention, Viewpoint, anchor_frame, relation};
use crate::perceive::PerceiveError;
use crate::perceive::config::ResponseFormat;
use crate::perceive::vlm::{ChatClient, ChatSettings, extract_json};

/// Stage 1's prompt.
pub const CATEGORIES_PROMPT: &str = include_str!("../../prompts/ground_categories.md");
/// Stage 2's prompt.
pub const SELECT_PROMPT: &str = include_str!("../../prompts/ground_select.md");
/// The re-ask after an id that is not a candidate.
pub const RETRY_PROMPT: &str = include_str!("../../prompts/ground_retry.md");

/// The `[llm]` section: the grounding LLM's endpoint.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LlmConfig {
    /// Base URL, e.g. `http://127.0.0.1:8000` (the client appends `/v1/chat/completions`).
    pub base_url: String,
    pub model: String,
    /// Name of an environment variable holding the API key (sent as a bearer token).
    pub api_key_env: Option<String>,
    /// Seconds per request.
    pub timeout_s: f64,
    /// Extra attempts after a transient transport failure (timeout, 408, 429, 5xx).
    pub retries: u32,
    pub retry_backoff_ms: u64,
    /// Re-asks after an answer whose id is not a target candidate.
    pub id_retries: u32,
    /// How structured answers are requested (`json_object` suits llama.cpp and vLLM,
    /// `json_schema` OpenAI, `none` parses free text).
    pub response_format: ResponseFormat,
    pub max_tokens: u32,
    pub temperature: f32,
    pub max_concurrency: usize,
    /// Most nodes sent in stage 2 (targets first, then anchors).
    pub max_candidates: usize,
    /// Most computed relations sent in stage 2 (nearest pairs first).
    pub max_relations: usize,
}

impl Default for LlmConfig {
    fn default() -> Self {
        LlmConfig {
            base_url: "http://127.0.0.1:8000".into(),
            model: "default".into(),
            api_key_env: None,
            timeout_s: 30.0,
            retries: 1,
            retry_backoff_ms: 200,
            id_retries: 2,
            response_format: ResponseFormat::JsonObject,
            max_tokens: 200,
            temperature: 0.0,
            max_concurrency: 8,
            max_candidates: 40,
            max_relations: 120,
        }
    }
}

impl LlmConfig {
    /// Refuses values that cannot work, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.timeout_s > 0.0 && self.timeout_s.is_finite()) {
            return Err(format!(
                "llm.timeout_s: {} must be positive",
                self.timeout_s
            ));
        }
        if self.max_concurrency == 0 {
            return Err("llm.max_concurrency: must be at least 1".into());
        }
        if self.max_candidates == 0 {
            return Err("llm.max_candidates: must be at least 1".into());
        }
        if !(self.base_url.starts_with("http://") || self.base_url.starts_with("https://")) {
            return Err(format!(
                "llm.base_url: {:?} is not an http:// or https:// URL",
                self.base_url
            ));
        }
        Ok(())
    }

    pub fn chat_settings(&self) -> ChatSettings {
        ChatSettings {
            endpoint: self.base_url.clone(),
            model: self.model.clone(),
            api_key_env: self.api_key_env.clone(),
            timeout_s: self.timeout_s,
            max_concurrency: self.max_concurrency,
            retries: self.retries,
            retry_backoff_ms: self.retry_backoff_ms,
            response_format: self.response_format,
            max_tokens: self.max_tokens,
            temperature: self.temperature,
        }
    }
}

/// A chat model: one completion over a conversation.
pub trait ChatModel: Send + Sync {
    fn complete<'a>(
        &'a self,
        messages: &'a [Value],
        schema: &'a Value,
    ) -> BoxFuture<'a, Result<String, PerceiveError>>;
}

impl ChatModel for ChatClient {
    fn complete<'a>(
        &'a self,
        messages: &'a [Value],
        schema: &'a Value,
    ) -> BoxFuture<'a, Result<String, PerceiveError>> {
        Box::pin(self.chat_messages(messages, schema))
    }
}

/// Which path answered a grounding query.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum GroundPath {
    Llm,
    Spatial,
}

/// What the LLM said, for the response.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct LlmTrace {
    /// Chat requests made.
    pub calls: u32,
    /// Stage 1's target and anchor categories, as matched to the scene's labels.
    pub target_labels: Vec<String>,
    pub anchor_labels: Vec<String>,
    /// Ids the LLM answered that were not target candidates, in order.
    pub refused_ids: Vec<String>,
}

/// A grounding answer of either path.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct GroundResult {
    pub path: GroundPath,
    #[serde(flatten)]
    pub grounding: Grounding,
    /// Why the LLM path was left for the spatial reasoner.
    pub fallback_reason: Option<String>,
    /// The LLM's part, when it was asked.
    pub llm: Option<LlmTrace>,
}

fn fill(template: &str, vars: &[(&str, String)]) -> String {
    let mut s = template.to_string();
    for (k, v) in vars {
        s = s.replace(&format!("{{{{{k}}}}}"), v);
    }
    s
}

fn user(text: String) -> Value {
    json!({"role": "user", "content": text})
}

fn assistant(text: &str) -> Value {
    json!({"role": "assistant", "content": text})
}

/// Stage 1's answer: the target and anchor names.
pub fn parse_categories(answer: &str) -> Option<(String, Vec<String>)> {
    let v = extract_json(answer)?;
    let target = v.get("target")?.as_str()?.trim().to_string();
    if target.is_empty() {
        return None;
    }
    let anchors = match v.get("anchors") {
        Some(Value::Array(a)) => a
            .iter()
            .filter_map(|x| x.as_str())
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .collect(),
        Some(Value::String(s)) if !s.trim().is_empty() => vec![s.trim().to_string()],
        _ => Vec::new(),
    };
    Some((target, anchors))
}

/// Stage 2's answer: the id (a number, or a string of digits) and the explanation.
pub fn parse_selection(answer: &str) -> Result<(u32, String), String> {
    let v = extract_json(answer).ok_or_else(|| {
        format!(
            "the answer is not JSON: {:?}",
            answer.chars().take(120).collect::<String>()
        )
    })?;
    let id = match v.get("id") {
        Some(Value::Number(n)) => n.as_u64().and_then(|x| u32::try_from(x).ok()),
        Some(Value::String(s)) => s.trim().parse::<u32>().ok(),
        _ => None,
    };
    let explanation = v
        .get("explanation")
        .and_then(|e| e.as_str())
        .unwrap_or("")
        .trim()
        .to_string();
    match id {
        Some(id) => Ok((id, explanation)),
        None => Err(format!(
            "the answer has no numeric \"id\": {}",
            v.to_string().chars().take(120).collect::<String>()
        )),
    }
}

fn categories_block(g: &QueryGraph) -> String {
    g.labels
        .iter()
        .map(|(l, v)| format!("- {l} ({})", v.len()))
        .collect::<Vec<_>>()
        .join("\n")
}

fn viewpoint_words(c: Convention) -> &'static str {
    match c {
        Convention::AnchorFront => "from the anchor's own front (left is the anchor's own left)",
        Convention::RoomCentre => "by an observer at the room centre looking at the anchor",
        Convention::CameraLookAt => "by the robot's camera looking at the anchor",
        Convention::CameraAxes => "along the robot's camera axes",
    }
}

fn round2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// Three numbers to two decimals, space-separated (a box's centre or size).
fn triple(v: [f64; 3]) -> String {
    format!("{:.2} {:.2} {:.2}", v[0], v[1], v[2])
}

/// The stage-2 payload: nodes, kept edges among them, computed relations (module doc).
pub fn selection_payload(
    g: &QueryGraph,
    targets: &[usize],
    anchors: &[usize],
    vp: &Viewpoint,
    cfg: &LlmConfig,
) -> (String, String, String, String) {
    let mut nodes: Vec<(usize, &str)> = targets.iter().map(|&i| (i, "target")).collect();
    for &a in anchors {
        if !targets.contains(&a) {
            nodes.push((a, "anchor"));
        }
    }
    nodes.truncate(cfg.max_candidates);
    let ids: Vec<usize> = nodes.iter().map(|x| x.0).collect();
    let node_lines: Vec<String> = nodes
        .iter()
        .map(|&(i, role)| {
            let n = &g.nodes[i];
            let o = &n.obb;
            let caption = if n.caption.trim().is_empty() {
                String::new()
            } else {
                format!(": {}", n.caption.trim())
            };
            format!(
                "- {} {} ({role}){caption}; centre {}, size {}",
                n.label_or_object(),
                n.id,
                triple(o.center),
                triple(o.size)
            )
        })
        .collect();
    let edge_lines: Vec<String> = g
        .edges
        .iter()
        .filter(|e| ids.contains(&e.subject) && ids.contains(&e.object))
        .map(|e| {
            format!(
                "- {} {} {} {} {}",
                g.nodes[e.subject].label_or_object(),
                g.nodes[e.subject].id,
                e.predicate,
                g.nodes[e.object].label_or_object(),
                g.nodes[e.object].id
            )
        })
        .collect();
    let mut rels = Vec::new();
    let mut convention = Convention::RoomCentre;
    for &(t, role) in &nodes {
        if role != "target" {
            continue;
        }
        for &(a, arole) in &nodes {
            if arole != "anchor" || a == t {
                continue;
            }
            let r = relation(g, t, a, vp);
            convention = anchor_frame(g, &g.nodes[a], vp).convention;
            rels.push(r);
        }
    }
    rels.sort_by(|x, y| x.distance.total_cmp(&y.distance));
    rels.truncate(cfg.max_relations);
    let name = |id: u32| {
        g.index_of(id)
            .map(|i| format!("{} {id}", g.nodes[i].label_or_object()))
            .unwrap_or_else(|| id.to_string())
    };
    let rel_lines: Vec<String> = rels
        .iter()
        .map(|r| {
            let mut line = format!(
                "- {} / {}: {:.2} m",
                name(r.subject),
                name(r.object),
                round2(r.distance)
            );
            for p in &r.predicates {
                line.push_str(", ");
                line.push_str(p);
            }
            line
        })
        .collect();
    let or_none = |v: Vec<String>| {
        if v.is_empty() {
            "(none)".to_string()
        } else {
            v.join("\n")
        }
    };
    (
        or_none(node_lines),
        or_none(edge_lines),
        or_none(rel_lines),
        viewpoint_words(convention).to_string(),
    )
}

/// A name the LLM gave, matched to the scene's labels.
fn labels_for(
    g: &QueryGraph,
    name: &str,
    emb: Option<&dyn QueryEmbedder>,
    cfg: &QueryConfig,
) -> Result<Vec<usize>, QueryError> {
    let np: NounPhrase = match parse(name) {
        Ok(r) => r.target,
        Err(_) => return Ok(vec![]),
    };
    Ok(match_phrase(g, &np, emb, cfg)?
        .nodes
        .into_iter()
        .map(|x| x.0)
        .collect())
}

/// Ground with the LLM, falling back to the spatial reasoner (module doc). The embedder and
/// the geometry run on the blocking pool.
pub async fn ground_llm(
    g: Arc<QueryGraph>,
    text: &str,
    emb: Option<Arc<dyn QueryEmbedder>>,
    vp: &Viewpoint,
    cfg: &QueryConfig,
    llm: &dyn ChatModel,
    lcfg: &LlmConfig,
) -> Result<GroundResult, QueryError> {
    super::check_text("text", text, cfg.max_text_chars)?;
    vp.validate(&g)?;
    let mut trace = LlmTrace::default();
    let outcome = ask(&g, text, emb.clone(), vp, cfg, llm, lcfg, &mut trace).await?;
    match outcome {
        Ok(grounding) => Ok(GroundResult {
            path: GroundPath::Llm,
            grounding,
            fallback_reason: None,
            llm: Some(trace),
        }),
        Err(reason) => {
            tracing::info!(%reason, "LLM grounding fell back to the spatial reasoner");
            let (g2, t2, vp2, c2) = (g.clone(), text.to_string(), vp.clone(), cfg.clone());
            let grounding =
                blocking(move || ground_spatial(&g2, &t2, emb.as_deref(), &vp2, &c2)).await?;
            Ok(GroundResult {
                path: GroundPath::Spatial,
                grounding,
                fallback_reason: Some(reason),
                llm: Some(trace),
            })
        }
    }
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, QueryError> + Send + 'static,
) -> Result<T, QueryError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| QueryError::bad("internal", format!("query task failed: {e}")))?
}

/// The two stages; `Ok(Err(reason))` asks for the fallback.
#[allow(clippy::too_many_arguments)]
async fn ask(
    g: &Arc<QueryGraph>,
    text: &str,
    emb: Option<Arc<dyn QueryEmbedder>>,
    vp: &Viewpoint,
    cfg: &QueryConfig,
    llm: &dyn ChatModel,
    lcfg: &LlmConfig,
    trace: &mut LlmTrace,
) -> Result<Result<Grounding, String>, QueryError> {
    if g.labels.is_empty() {
        return Ok(Err("the scene graph has no labelled nodes to name".into()));
    }
    // Only the key the model must write first is required: servers that turn the schema into
    // a grammar (llama.cpp) emit required properties first and the others after them, in the
    // order they arrive, which here is alphabetical; the target is the key that matters most.
    let schema1 = json!({"type": "object", "properties": {
        "target": {"type": "string"},
        "anchors": {"type": "array", "items": {"type": "string"}}},
        "required": ["target"]});
    let prompt1 = fill(
        CATEGORIES_PROMPT,
        &[
            ("categories", categories_block(g)),
            ("query", text.trim().to_string()),
        ],
    );
    trace.calls += 1;
    let answer1 = match llm.complete(&[user(prompt1)], &schema1).await {
        Ok(a) => a,
        Err(e) => return Ok(Err(format!("stage 1: {e}"))),
    };
    let Some((target_name, anchor_names)) = parse_categories(&answer1) else {
        return Ok(Err(format!(
            "stage 1: no {{\"target\", \"anchors\"}} in the answer {:?}",
            answer1.chars().take(120).collect::<String>()
        )));
    };
    let (g1, c1, e1) = (g.clone(), cfg.clone(), emb.clone());
    let (tn, an) = (target_name.clone(), anchor_names.clone());
    let (targets, anchors) = blocking(move || {
        let t = labels_for(&g1, &tn, e1.as_deref(), &c1)?;
        let mut a: Vec<usize> = Vec::new();
        for name in &an {
            for i in labels_for(&g1, name, e1.as_deref(), &c1)? {
                if !a.contains(&i) {
                    a.push(i);
                }
            }
        }
        Ok((t, a))
    })
    .await?;
    let names = |v: &[usize]| {
        let mut out: Vec<String> = Vec::new();
        for &i in v {
            let l = g.nodes[i].label_or_object().to_string();
            if !out.contains(&l) {
                out.push(l);
            }
        }
        out
    };
    trace.target_labels = names(&targets);
    trace.anchor_labels = names(&anchors);
    if targets.is_empty() {
        return Ok(Err(format!(
            "stage 1 named the target {target_name:?}, which matches no category of the scene"
        )));
    }
    let targets: Vec<usize> = targets.into_iter().take(lcfg.max_candidates).collect();
    let (g2, vp2, l2, t2, a2) = (
        g.clone(),
        vp.clone(),
        lcfg.clone(),
        targets.clone(),
        anchors.clone(),
    );
    let (nodes, edges, relations, viewpoint) =
        blocking(move || Ok(selection_payload(&g2, &t2, &a2, &vp2, &l2))).await?;
    let prompt2 = fill(
        SELECT_PROMPT,
        &[
            ("query", text.trim().to_string()),
            ("nodes", nodes),
            ("edges", edges),
            ("relations", relations),
            ("viewpoint", viewpoint),
        ],
    );
    let ids: Vec<u32> = targets.iter().map(|&i| g.nodes[i].id).collect();
    let schema2 = json!({"type": "object", "properties": {
        "id": {"type": "integer", "enum": ids},
        "explanation": {"type": "string"}},
        "required": ["id"]});
    let mut messages = vec![user(prompt2)];
    let id_list = ids
        .iter()
        .map(|i| i.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    for attempt in 0..=lcfg.id_retries {
        trace.calls += 1;
        let answer = match llm.complete(&messages, &schema2).await {
            Ok(a) => a,
            Err(e) => return Ok(Err(format!("stage 2: {e}"))),
        };
        let problem = match parse_selection(&answer) {
            Ok((id, explanation)) if ids.contains(&id) => {
                let i = g.index_of(id).expect("candidate ids exist");
                let mut considered: Vec<Considered> = targets
                    .iter()
                    .map(|&t| Considered {
                        id: g.nodes[t].id,
                        role: "target".into(),
                        cost: None,
                    })
                    .collect();
                considered.extend(anchors.iter().filter(|a| !targets.contains(a)).map(|&a| {
                    Considered {
                        id: g.nodes[a].id,
                        role: "anchor".into(),
                        cost: None,
                    }
                }));
                let explanation = if explanation.is_empty() {
                    format!("the LLM chose {} {}", g.nodes[i].label_or_object(), id)
                } else {
                    explanation
                };
                return Ok(Ok(Grounding {
                    node: Some(answer_node(g, i)),
                    score: 1.0 / targets.len() as f64,
                    explanation,
                    relation: parse(text).ok().and_then(|r| r.relation),
                    target_labels: trace.target_labels.clone(),
                    anchor_labels: trace.anchor_labels.clone(),
                    considered,
                }));
            }
            Ok((id, _)) => {
                trace.refused_ids.push(id.to_string());
                format!("{id} is not one of the candidate targets.")
            }
            Err(e) => {
                trace.refused_ids.push(answer.chars().take(40).collect());
                format!("That answer could not be read ({e}).")
            }
        };
        if attempt == lcfg.id_retries {
            return Ok(Err(format!(
                "stage 2: no valid target id after {} answers (last: {problem})",
                attempt + 1
            )));
        }
        messages.push(assistant(&answer));
        messages.push(user(fill(
            RETRY_PROMPT,
            &[("problem", problem), ("ids", id_list.clone())],
        )));
    }
    unreachable!("the loop returns on its last attempt")
}

#[cfg(test)]
mod tests {
    use super::super::index::tests::{graph, node};
    use super::*;
    use std::sync::Mutex;

    /// Answers from a script; records every conversation.
    struct Script {
        answers: Mutex<Vec<Result<String, PerceiveError>>>,
        seen: Mutex<Vec<Vec<Value>>>,
    }

    impl Script {
        fn new(answers: Vec<Result<&str, &str>>) -> Script {
            Script {
                answers: Mutex::new(
                    answers
                        .into_iter()
                        .rev()
                        .map(|a| {
                            a.map(str::to_string).map_err(|m| PerceiveError::Endpoint {
                                endpoint: "script".into(),
                                message: m.into(),
                                transient: true,
                            })
                        })
                        .collect(),
                ),
                seen: Mutex::new(Vec::new()),
            }
        }
    }

    impl ChatModel for Script {
        fn complete<'a>(
            &'a self,
            messages: &'a [Value],
            _schema: &'a Value,
        ) -> BoxFuture<'a, Result<String, PerceiveError>> {
            self.seen.lock().unwrap().push(messages.to_vec());
            let a = self
                .answers
                .lock()
                .unwrap()
                .pop()
                .unwrap_or_else(|| Ok("{}".into()));
            Box::pin(async move { a })
        }
    }

    fn room() -> Arc<QueryGraph> {
        let nodes = vec![
            node(1, "table", [2.0, 2.0, 0.0], [3.0, 3.0, 0.75]),
            node(2, "chair", [1.3, 2.3, 0.0], [1.7, 2.7, 0.9]),
            node(3, "chair", [4.8, 4.3, 0.0], [5.2, 4.7, 0.9]),
            node(4, "lamp", [0.0, 0.0, 0.0], [0.3, 0.3, 1.5]),
        ];
        Arc::new(QueryGraph::new(&graph(nodes, vec![], 0)))
    }

    async fn run(s: &Script) -> GroundResult {
        ground_llm(
            room(),
            "the chair closest to the table",
            None,
            &Viewpoint::Auto,
            &QueryConfig::default(),
            s,
            &LlmConfig::default(),
        )
        .await
        .unwrap()
    }

    #[tokio::test]
    async fn llm_answer_is_taken_when_it_names_a_candidate() {
        let s = Script::new(vec![
            Ok(r#"{"target": "chair", "anchors": ["table"]}"#),
            Ok(r#"{"id": 3, "explanation": "because"}"#),
        ]);
        let r = run(&s).await;
        assert_eq!(r.path, GroundPath::Llm);
        assert_eq!(
            r.grounding.node.unwrap().id,
            3,
            "the LLM's pick, even if wrong"
        );
        assert_eq!(r.grounding.explanation, "because");
        let seen = s.seen.lock().unwrap();
        let stage2 = seen[1][0]["content"].as_str().unwrap();
        // Only the matching nodes go to stage 2, with computed relations.
        assert!(
            stage2.contains("- chair 2 (target)") && stage2.contains("- chair 3 (target)"),
            "{stage2}"
        );
        assert!(
            stage2.contains("- table 1 (anchor)") && !stage2.contains("lamp 4"),
            "{stage2}"
        );
        assert!(stage2.contains("- chair 2 / table 1: "), "{stage2}");
        assert!(
            stage2
                .trim_end()
                .ends_with("\"the chair closest to the table\""),
            "the sentence comes last: {stage2}"
        );
        let stage1 = seen[0][0]["content"].as_str().unwrap();
        assert!(
            stage1.contains("- chair (2)") && stage1.contains("- lamp (1)"),
            "{stage1}"
        );
        assert!(
            stage1
                .trim_end()
                .ends_with("\"the chair closest to the table\""),
            "{stage1}"
        );
    }

    #[tokio::test]
    async fn llm_invented_ids_are_refused_and_asked_again() {
        let s = Script::new(vec![
            Ok(r#"{"target": "chair", "anchors": ["table"]}"#),
            Ok(r#"{"id": 99, "explanation": "made up"}"#),
            Ok(r#"{"id": 1, "explanation": "the anchor"}"#),
            Ok(r#"{"id": "2", "explanation": "closest"}"#),
        ]);
        let r = run(&s).await;
        assert_eq!(r.path, GroundPath::Llm);
        assert_eq!(r.grounding.node.unwrap().id, 2);
        let t = r.llm.unwrap();
        assert_eq!(t.refused_ids, vec!["99", "1"]);
        assert_eq!(t.calls, 4);
        let seen = s.seen.lock().unwrap();
        let last = &seen[3];
        assert_eq!(last.len(), 5, "the conversation grows with each re-ask");
        let retry = last[4]["content"].as_str().unwrap();
        assert!(
            retry.contains("1 is not one of") && retry.contains("2, 3"),
            "{retry}"
        );
    }

    #[tokio::test]
    async fn llm_faults_fall_back_to_the_spatial_reasoner() {
        for (answers, want) in [
            (
                vec![Err("timed out")],
                "stage 1: endpoint script: timed out",
            ),
            (vec![Ok("I think it is a chair.")], "stage 1: no"),
            (
                vec![Ok(r#"{"target": "giraffe", "anchors": []}"#)],
                "matches no category",
            ),
            (
                vec![
                    Ok(r#"{"target": "chair", "anchors": ["table"]}"#),
                    Err("connection failed"),
                ],
                "stage 2: endpoint script: connection failed",
            ),
            (
                vec![
                    Ok(r#"{"target": "chair", "anchors": ["table"]}"#),
                    Ok("junk"),
                    Ok(r#"{"id": 7}"#),
                    Ok(r#"{"explanation": "no id"}"#),
                ],
                "no valid target id after 3 answers",
            ),
        ] {
            let s = Script::new(answers);
            let r = run(&s).await;
            assert_eq!(r.path, GroundPath::Spatial);
            let reason = r.fallback_reason.unwrap();
            assert!(reason.contains(want), "{reason}");
            assert_eq!(r.grounding.node.unwrap().id, 2, "the spatial answer");
        }
    }

    #[test]
    fn answer_parsers_read_json_and_refuse_junk() {
        assert_eq!(
            parse_categories("```json\n{\"target\": \"Chair \", \"anchors\": \"table\"}\n```"),
            Some(("Chair".into(), vec!["table".into()]))
        );
        assert_eq!(parse_categories(r#"{"target": ""}"#), None);
        assert_eq!(parse_categories("a chair"), None);
        assert_eq!(
            parse_selection(r#"Sure! {"id": 12, "explanation": "x"}"#),
            Ok((12, "x".into()))
        );
        assert!(parse_selection(r#"{"id": -3}"#).is_err());
        assert!(parse_selection(r#"{"id": 1.5}"#).is_err());
        assert!(parse_selection("no").unwrap_err().contains("not JSON"));
    }

    #[test]
    fn prompts_hold_their_placeholders() {
        for (p, keys) in [
            (CATEGORIES_PROMPT, &["categories", "query"][..]),
            (
                SELECT_PROMPT,
                &["query", "nodes", "edges", "relations", "viewpoint"][..],
            ),
            (RETRY_PROMPT, &["problem", "ids"][..]),
        ] {
            for k in keys {
                assert!(p.contains(&format!("{{{{{k}}}}}")), "{k}");
            }
        }
        assert_eq!(fill("a {{x}} b {{x}}", &[("x", "1".into())]), "a 1 b 1");
        assert!(LlmConfig::default().validate().is_ok());
        let bad = LlmConfig {
            base_url: "ftp://x".into(),
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("llm.base_url"));
    }
}

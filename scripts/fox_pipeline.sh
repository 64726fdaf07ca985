#!/usr/bin/env bash
# fox through the pipeline: start the daemon on a fresh data folder, upload fox's images and
# COLMAP model over REST (a tar body), run ingest → reconstruct → cluster (no perception, no
# graph: the cluster stage then works on colour), wait for the end, print each stage's wall
# seconds, the held-out PSNR, the Gaussian and cluster counts. docs/results.md, "Fox through the
# pipeline", has the figures of one run.
#
#   scripts/fox_pipeline.sh [--iterations N] [--downscale D] [--data DIR] [--bin PATH] [--port P]
#
# The reconstruct stage runs the README's fox recipe (`max_gaussians` 120000; densification
# from 1/3 to 4/5 of the run and the position learning rate decaying over all of it, which at
# 1500 iterations are its 500, 1200 and 1500). Needs curl, jq and tar; the daemon is built with
# `cargo build` (the dev profile, optimised) unless --bin names another.
set -euo pipefail

iterations=1500
downscale=4
root="$(cd "$(dirname "$0")/.." && pwd)"
data="${GG_DATA_DIR:-$root/../shared/data}/fox"
bin="$root/target/debug/gaussiangraph"
port=18480
while [ $# -gt 0 ]; do
    case "$1" in
        --iterations) iterations="$2"; shift 2 ;;
        --downscale) downscale="$2"; shift 2 ;;
        --data) data="$2"; shift 2 ;;
        --bin) bin="$2"; shift 2 ;;
        --port) port="$2"; shift 2 ;;
        -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
        *) echo "fox_pipeline.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
[ -d "$data/images" ] && [ -d "$data/sparse" ] || { echo "fox_pipeline.sh: $data has no images/ and sparse/" >&2; exit 1; }
[ -x "$bin" ] || { echo "fox_pipeline.sh: no daemon at $bin (cargo build)" >&2; exit 1; }

work="$(mktemp -d /tmp/fox-pipeline.XXXXXX)"
url="http://127.0.0.1:$port"
"$bin" serve --data-dir "$work/data" --http-addr "127.0.0.1:$port" --grpc-addr 127.0.0.1:0 \
    >"$work/daemon.log" 2>&1 &
daemon=$!
trap 'kill "$daemon" 2>/dev/null; wait "$daemon" 2>/dev/null || true' EXIT
for _ in $(seq 1 120); do
    curl -sf "$url/readyz" >/dev/null && break
    kill -0 "$daemon" 2>/dev/null || { cat "$work/daemon.log" >&2; exit 1; }
    sleep 0.5
done
curl -sf "$url/readyz" >/dev/null || { echo "fox_pipeline.sh: the daemon did not get ready" >&2; exit 1; }

# Only images/ and the COLMAP model travel, so the COLMAP poses are the ones used.
tar -C "$data" -cf "$work/fox.tar" images sparse
params=$(jq -cn --argjson it "$iterations" --argjson ds "$downscale" '{
    perceive: false, graph: false,
    reconstruct: {iterations: $it, downscale: $ds, instance_masks: false, max_gaussians: 120000,
                  densify_from: ($it / 3 | floor), densify_until: ($it * 4 / 5 | floor),
                  position_lr_max_steps: $it},
    cluster: true}')
echo "pipeline params: $params" >&2
reply=$(curl -sf -X POST -H 'content-type: application/x-tar' --data-binary "@$work/fox.tar" \
    "$url/v1/scenes?name=fox&pipeline=true&pipeline_params=$(jq -rn --arg p "$params" '$p|@uri')")
pipeline=$(jq -r '.pipeline.id' <<<"$reply")
scene=$(jq -r '.scene.id' <<<"$reply")
echo "scene $scene, pipeline $pipeline" >&2

last=""
while :; do
    p=$(curl -sf "$url/v1/pipelines/$pipeline")
    state=$(jq -r '.state' <<<"$p")
    line=$(jq -r '[.stages[] | select(.state == "running" or .state == "queued") | "\(.kind) \(.message)"] | join("; ")' <<<"$p")
    if [ "$line" != "$last" ]; then echo "$(date -u +%T) $line" >&2; last="$line"; fi
    [ "$state" = running ] || break
    sleep 10
done
echo "pipeline $state" >&2
[ "$state" = succeeded ] || { jq . <<<"$p" >&2; exit 1; }

echo "| stage | state | wall s |"
echo "| --- | --- | ---: |"
for row in $(jq -r '.stages[] | "\(.kind),\(.state),\(.job_id // "")"' <<<"$p"); do
    IFS=, read -r kind st job <<<"$row"
    secs="-"
    if [ -n "$job" ]; then
        j=$(curl -sf "$url/v1/jobs/$job")
        secs=$(jq -r '((.finished_at_ms - .started_at_ms) / 1000 * 10 | round / 10)' <<<"$j")
        echo "$j" >"$work/job-$kind.json"
    fi
    echo "| $kind | $st | $secs |"
done
r="$work/job-reconstruct.json"
c="$work/job-cluster.json"
echo
echo "held-out PSNR $(jq -r '.metrics.test_psnr * 100 | round / 100' "$r") dB, SSIM $(jq -r '.metrics.test_ssim * 1000 | round / 1000' "$r") over $(jq -r '.metrics.test_views' "$r") views"
echo "$(jq -r '.metrics.n_gaussians' "$r") Gaussians, $(jq -r '.metrics.iterations' "$r") iterations at $(jq -r '.metrics.iterations_per_s * 100 | round / 100' "$r") it/s"
echo "$(jq -r '.metrics.n_clusters' "$c") clusters on $(jq -r '.metrics.features' "$c") features ($(jq -r '.metrics.n_gaussians' "$c") Gaussians), largest $(jq -r '.metrics.largest_cluster' "$c")"
echo "clusters stored: $(curl -sf "$url/v1/scenes/$scene/clusters" | jq 'if type == "array" then length else (.clusters | length) end')"
echo "load average at the end: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "data folder: $work"

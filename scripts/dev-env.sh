# Environment for running gaussiangraph's tests and tools; source it: `source scripts/dev-env.sh`.
# - XDG_RUNTIME_DIR: a private 0700 folder, which silences Mesa's (harmless) lavapipe warning.
# - The model environment written by scripts/setup_models.sh (ORT_DYLIB_PATH, GG_MODEL_DIR,
#   GG_LLM_MODEL, GG_PYTHON), when it has been run.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
  export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/gaussiangraph-xdg-$(id -u)"
  mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
fi
_gg_models="${GG_MODEL_DIR:-$HOME/.cache/gaussiangraph/models}"
if [ -f "$_gg_models/env.sh" ]; then
  # shellcheck disable=SC1091
  . "$_gg_models/env.sh"
fi
unset _gg_models

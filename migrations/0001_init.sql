-- Scenes, their views and blobs, and the persistent job queue with its events.
-- Timestamps are Unix milliseconds. JSON columns hold serde_json text.

CREATE TABLE scenes (
    id            TEXT PRIMARY KEY,
    name          TEXT NOT NULL,
    state         TEXT NOT NULL,             -- uploaded | ingested
    format        TEXT NOT NULL,             -- colmap_binary | colmap_text | transforms | gaussians
    n_views       INTEGER NOT NULL,
    n_points      INTEGER NOT NULL,
    n_gaussians   INTEGER NOT NULL DEFAULT 0,
    bounds        TEXT,                      -- JSON SceneBounds, NULL until known
    cameras       TEXT NOT NULL,             -- JSON [CameraSummary]
    warnings      TEXT NOT NULL,             -- JSON [string]
    input_bytes   INTEGER NOT NULL,
    created_at    INTEGER NOT NULL,
    updated_at    INTEGER NOT NULL
);

CREATE TABLE views (
    scene_id   TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    idx        INTEGER NOT NULL,
    name       TEXT NOT NULL,
    intrinsics TEXT NOT NULL,                -- JSON Intrinsics
    pose       TEXT NOT NULL,                -- JSON Pose (OpenCV world-to-camera)
    PRIMARY KEY (scene_id, idx)
);

CREATE TABLE blobs (
    scene_id   TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    kind       TEXT NOT NULL,                -- input | pyramid | gaussians | ...
    path       TEXT NOT NULL,                -- relative to the scene's blob folder
    bytes      INTEGER NOT NULL,
    created_at INTEGER NOT NULL,
    PRIMARY KEY (scene_id, path)
);

CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    kind             TEXT NOT NULL,
    scene_id         TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    params           TEXT NOT NULL,          -- JSON object
    state            TEXT NOT NULL,          -- queued | running | succeeded | failed | cancelled
    attempts         INTEGER NOT NULL DEFAULT 0,
    max_attempts     INTEGER NOT NULL,
    lease_owner      TEXT,
    lease_expires_at INTEGER,
    run_after        INTEGER NOT NULL,       -- not leased before this time (retry backoff)
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    progress         REAL NOT NULL DEFAULT 0,
    stage            TEXT NOT NULL DEFAULT '',
    message          TEXT NOT NULL DEFAULT '',
    metrics          TEXT NOT NULL DEFAULT '{}',
    error            TEXT,
    completions      INTEGER NOT NULL DEFAULT 0, -- times a worker finished it; must end at most 1
    created_at       INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER,
    updated_at       INTEGER NOT NULL
);

CREATE INDEX jobs_lease ON jobs(state, run_after, created_at);
CREATE INDEX jobs_scene ON jobs(scene_id);

CREATE TABLE job_events (
    seq      INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id   TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    at       INTEGER NOT NULL,
    state    TEXT NOT NULL,
    progress REAL NOT NULL,
    stage    TEXT NOT NULL,
    message  TEXT NOT NULL,
    metrics  TEXT NOT NULL
);

CREATE INDEX job_events_job ON job_events(job_id, seq);

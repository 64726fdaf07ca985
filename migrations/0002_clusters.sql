-- Clusters of a scene's Gaussians (the `cluster` job). Labels per Gaussian live in the scene's
-- gaussians.ply (`cluster_id`); these rows are the per-cluster summary the graph stage reads.

CREATE TABLE clusters (
    scene_id       TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    id             INTEGER NOT NULL,
    size           INTEGER NOT NULL,
    centre         TEXT NOT NULL,            -- JSON [x, y, z]
    centre_feature TEXT NOT NULL,            -- JSON [f32; feature_dim]
    bbox_min       TEXT NOT NULL,            -- JSON [x, y, z]
    bbox_max       TEXT NOT NULL,            -- JSON [x, y, z]
    created_at     INTEGER NOT NULL,
    PRIMARY KEY (scene_id, id)
);

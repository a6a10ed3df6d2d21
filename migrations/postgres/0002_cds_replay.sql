-- One-time ids of CDS Hooks tokens, shared by the replicas (see migrations/sqlite/0004). The
-- service's role needs INSERT, UPDATE, DELETE and SELECT here (README, "Deploying with
-- PostgreSQL"): rows are replaced once stale and forgotten after their token's life.
CREATE TABLE cds_replay (
    id_sha256    TEXT   PRIMARY KEY,
    expires_at_s BIGINT NOT NULL
);

CREATE INDEX cds_replay_expiry ON cds_replay (expires_at_s);

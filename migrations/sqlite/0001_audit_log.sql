-- The audit log: one append-only, hash-chained record per recommendation and per feedback.
--
-- `content` is the record's canonical JSON as hashed; the other columns are copies of some of its
-- fields, for queries. `hash` = SHA-256 over `prev_hash`, a newline and `content`; the first
-- record's `prev_hash` is the genesis value `sha256:` followed by 64 zeros. `GET /v1/audit/verify`
-- recomputes the chain and checks that the copies agree with `content`.

CREATE TABLE audit_log (
    seq               INTEGER PRIMARY KEY,           -- 1, 2, 3, ... without gaps
    kind              TEXT    NOT NULL CHECK (kind IN ('recommendation', 'feedback')),
    record_id         TEXT    NOT NULL UNIQUE,       -- UUID of the recommendation or feedback
    recommendation_id TEXT    NOT NULL,              -- the recommendation (itself, or the one fed back on)
    patient_id        TEXT,                          -- recommendations only
    protocol          TEXT,                          -- recommendations only
    decision_time_ms  INTEGER,                       -- recommendations only, Unix ms
    created_at        TEXT    NOT NULL,              -- RFC 3339, UTC
    key_id            TEXT    NOT NULL,              -- the caller's API key id (never the key)
    request_id        TEXT    NOT NULL,
    idempotency_key   TEXT,
    request_sha256    TEXT,                          -- of the request body, for idempotency
    content           TEXT    NOT NULL,
    prev_hash         TEXT    NOT NULL,
    hash              TEXT    NOT NULL
);

CREATE UNIQUE INDEX audit_log_idempotency ON audit_log (key_id, idempotency_key) WHERE idempotency_key IS NOT NULL;
CREATE INDEX audit_log_patient ON audit_log (patient_id, seq) WHERE kind = 'recommendation';
CREATE INDEX audit_log_recommendation ON audit_log (recommendation_id, seq);

-- Records are never updated or deleted.
CREATE TRIGGER audit_log_no_update BEFORE UPDATE ON audit_log
BEGIN
    SELECT RAISE(ABORT, 'audit_log is append-only: UPDATE refused');
END;

CREATE TRIGGER audit_log_no_delete BEFORE DELETE ON audit_log
BEGIN
    SELECT RAISE(ABORT, 'audit_log is append-only: DELETE refused');
END;

-- API keys: only the SHA-256 of each key is stored.
CREATE TABLE api_keys (
    id            TEXT PRIMARY KEY,                  -- the key's public id, part of the key
    role          TEXT NOT NULL CHECK (role IN ('integration', 'clinician', 'auditor')),
    secret_sha256 TEXT NOT NULL UNIQUE,
    created_at    TEXT NOT NULL
);

-- The PostgreSQL schema of the audit log, keys, page sessions and the access log: the same
-- tables and promises as migrations/sqlite/ (see there for each column), for replicas sharing
-- one database. `glycemic-cds migrate` runs this as the owner role; the service's role gets
-- INSERT and SELECT on the audit tables only (README, "Deploying with PostgreSQL").

CREATE TABLE audit_log (
    seq               BIGINT  PRIMARY KEY,
    kind              TEXT    NOT NULL CHECK (kind IN ('recommendation', 'feedback')),
    record_id         TEXT    NOT NULL UNIQUE,
    recommendation_id TEXT    NOT NULL,
    patient_id        TEXT,
    protocol          TEXT,
    decision_time_ms  BIGINT,
    created_at        TEXT    NOT NULL,
    key_id            TEXT    NOT NULL,
    request_id        TEXT    NOT NULL,
    idempotency_key   TEXT,
    request_sha256    TEXT,
    content           TEXT    NOT NULL,
    prev_hash         TEXT    NOT NULL,
    hash              TEXT    NOT NULL
);

CREATE UNIQUE INDEX audit_log_idempotency ON audit_log (key_id, idempotency_key) WHERE idempotency_key IS NOT NULL;
CREATE INDEX audit_log_patient ON audit_log (patient_id, seq) WHERE kind = 'recommendation';
CREATE INDEX audit_log_recommendation ON audit_log (recommendation_id, seq);
CREATE INDEX audit_log_feedback ON audit_log (recommendation_id, seq) WHERE kind = 'feedback';
CREATE INDEX audit_log_summary ON audit_log (protocol, decision_time_ms, patient_id, record_id)
    WHERE kind = 'recommendation';

-- Records are never updated, deleted or truncated, whoever asks.
CREATE FUNCTION refuse_change() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION '% is append-only: % refused', TG_TABLE_NAME, TG_OP;
END;
$$;

CREATE TRIGGER audit_log_no_update BEFORE UPDATE OR DELETE ON audit_log
    FOR EACH ROW EXECUTE FUNCTION refuse_change();
CREATE TRIGGER audit_log_no_truncate BEFORE TRUNCATE ON audit_log
    FOR EACH STATEMENT EXECUTE FUNCTION refuse_change();

CREATE TABLE api_keys (
    id            TEXT PRIMARY KEY,
    role          TEXT NOT NULL CHECK (role IN ('integration', 'clinician', 'auditor')),
    secret_sha256 TEXT NOT NULL UNIQUE,
    created_at    TEXT NOT NULL,
    user_label    TEXT,
    expires_at    TEXT,
    revoked_at    TEXT
);

CREATE TABLE ui_sessions (
    id_sha256     TEXT   PRIMARY KEY,
    key_id        TEXT   NOT NULL REFERENCES api_keys (id),
    created_at_ms BIGINT NOT NULL,
    last_seen_ms  BIGINT NOT NULL,
    expires_at_ms BIGINT NOT NULL,
    ended_at_ms   BIGINT
);

CREATE INDEX ui_sessions_key ON ui_sessions (key_id);

CREATE TABLE access_log (
    seq        BIGSERIAL PRIMARY KEY,
    at         TEXT NOT NULL,
    key_id     TEXT NOT NULL,
    user_label TEXT,
    action     TEXT NOT NULL,
    target     TEXT NOT NULL
);

CREATE TRIGGER access_log_no_update BEFORE UPDATE OR DELETE ON access_log
    FOR EACH ROW EXECUTE FUNCTION refuse_change();
CREATE TRIGGER access_log_no_truncate BEFORE TRUNCATE ON access_log
    FOR EACH STATEMENT EXECUTE FUNCTION refuse_change();

-- The clinician and auditor pages: keys labelled with a person, browser sessions, and the
-- append-only access log of page views and exports (spec/clinician-view.md, Decisions).

-- The person a key belongs to ("RN J. Smith"); NULL for a shared role key.
ALTER TABLE api_keys ADD COLUMN user_label TEXT;

-- The auditor's page counts and filters recommendations by their current feedback: a feedback
-- index that never touches recommendation rows, and a covering index of what the counts read.
CREATE INDEX audit_log_feedback ON audit_log (recommendation_id, seq) WHERE kind = 'feedback';
CREATE INDEX audit_log_summary ON audit_log (protocol, decision_time_ms, patient_id, record_id)
    WHERE kind = 'recommendation';

-- Browser sessions, made by pasting a clinician or auditor key at /ui/login. Only the SHA-256
-- of the session id (the cookie's value) is stored. A session ends at `expires_at_ms` (12 h
-- after login), after 15 minutes without a request, at logout (`ended_at_ms`), or when its key
-- is gone.
CREATE TABLE ui_sessions (
    id_sha256     TEXT    PRIMARY KEY,
    key_id        TEXT    NOT NULL REFERENCES api_keys (id),
    created_at_ms INTEGER NOT NULL,
    last_seen_ms  INTEGER NOT NULL,
    expires_at_ms INTEGER NOT NULL,
    ended_at_ms   INTEGER
);

CREATE INDEX ui_sessions_key ON ui_sessions (key_id);

-- Who looked at what, and when: every page view, picture and export. `target` names the
-- record, the patient or the filter; `user_label` is the key's label at the time.
CREATE TABLE access_log (
    seq        INTEGER PRIMARY KEY AUTOINCREMENT,
    at         TEXT    NOT NULL,                     -- RFC 3339, UTC
    key_id     TEXT    NOT NULL,
    user_label TEXT,
    action     TEXT    NOT NULL,
    target     TEXT    NOT NULL
);

CREATE TRIGGER access_log_no_update BEFORE UPDATE ON access_log
BEGIN
    SELECT RAISE(ABORT, 'access_log is append-only: UPDATE refused');
END;

CREATE TRIGGER access_log_no_delete BEFORE DELETE ON access_log
BEGIN
    SELECT RAISE(ABORT, 'access_log is append-only: DELETE refused');
END;

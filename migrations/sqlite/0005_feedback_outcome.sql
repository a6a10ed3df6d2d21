-- A feedback's outcome (`accepted` or `overridden`) gets its own column, copied from the record
-- as it is written, so that the auditor's outcome filters and counts no longer read the JSON
-- layout of a record. `GET /v1/audit/verify` checks the copy against the hashed content.
ALTER TABLE audit_log ADD COLUMN outcome TEXT CHECK (outcome IN ('accepted', 'overridden'));

-- Filled from the records already stored: the one update this log ever gets, made by the
-- migration with the append-only guard lifted for it and put back at once.
DROP TRIGGER audit_log_no_update;

UPDATE audit_log SET outcome = json_extract(content, '$.record.outcome') WHERE kind = 'feedback';

CREATE TRIGGER audit_log_no_update BEFORE UPDATE ON audit_log
BEGIN
    SELECT RAISE(ABORT, 'audit_log is append-only: UPDATE refused');
END;

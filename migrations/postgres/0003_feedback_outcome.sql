-- A feedback's outcome in its own column (see migrations/sqlite/0005), filled from the records
-- already stored with the append-only guard lifted for this one update, in the migration's
-- transaction.
ALTER TABLE audit_log ADD COLUMN outcome TEXT CHECK (outcome IN ('accepted', 'overridden'));

ALTER TABLE audit_log DISABLE TRIGGER audit_log_no_update;
UPDATE audit_log SET outcome = content::jsonb #>> '{record,outcome}' WHERE kind = 'feedback';
ALTER TABLE audit_log ENABLE TRIGGER audit_log_no_update;

-- A record may keep its content compressed (zstd, `serve --compress-content`): then
-- `content_zstd` holds the record's JSON compressed and `content` is empty. The chain's hash is
-- over the canonical, uncompressed text either way (src/store/content.rs).
ALTER TABLE audit_log ADD COLUMN content_zstd BYTEA;

-- One-time ids of CDS Hooks tokens (spec/scale-out.md: replay ids live in the database, so that
-- every replica refuses a token another one already accepted). The id is the SHA-256 of the
-- token's issuer and jti, never the token; a row is kept until its token could no longer be
-- accepted anyway (exp or iat + 300 s, plus the 60 s leeway), then forgotten by the writer.
CREATE TABLE cds_replay (
    id_sha256    TEXT    PRIMARY KEY,
    expires_at_s INTEGER NOT NULL
) WITHOUT ROWID;

CREATE INDEX cds_replay_expiry ON cds_replay (expires_at_s);

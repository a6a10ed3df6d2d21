-- Key lifetimes (spec/scale-out.md): a key may expire (`keys create --expires-in 90d`) and may
-- be revoked (`keys revoke ID`). Both are RFC 3339 UTC times; NULL means never / not revoked.
-- A revoked or expired key is refused with its own reason code, and its page sessions end.
ALTER TABLE api_keys ADD COLUMN expires_at TEXT;
ALTER TABLE api_keys ADD COLUMN revoked_at TEXT;

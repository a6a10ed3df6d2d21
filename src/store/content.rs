//! How a record's content is kept on disk: as its canonical text (`content`), or, when the
//! store compresses (`serve --compress-content`), as the record's JSON compressed with zstd
//! (`content_zstd`, with `content` left empty). The chain's hash is always over the canonical,
//! uncompressed text ([`chain::content`]), so a verifier, an export and every reader see the
//! same content either way; only the bytes on disk differ.

use crate::chain;

/// zstd's level for the content: its fastest standard level, which the measurement in
/// `benches/compression.py` and the README found enough (the content is mostly repeated keys).
pub const LEVEL: i32 = 1;

/// The record's JSON, compressed for `content_zstd`.
pub fn compress(record_json: &str) -> Vec<u8> {
    // Compressing a byte slice in memory fails only when zstd cannot allocate.
    zstd::bulk::compress(record_json.as_bytes(), LEVEL).unwrap_or_else(|e| panic!("zstd compression failed: {e}"))
}

/// The canonical content of record `seq` from its two stored columns; an error (in words) when
/// the compressed bytes do not decompress to text, or when both columns hold something.
pub fn canonical(seq: i64, content: String, content_zstd: Option<&[u8]>) -> Result<String, String> {
    let Some(bytes) = content_zstd else { return Ok(content) };
    if !content.is_empty() {
        return Err("the record holds both a plain and a compressed content".into());
    }
    let json =
        zstd::stream::decode_all(bytes).map_err(|e| format!("its compressed content does not decompress ({e})"))?;
    let json = String::from_utf8(json).map_err(|_| "its compressed content is not text".to_string())?;
    Ok(chain::content(seq, &json))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compressed_content_reads_back_as_the_canonical_text() {
        let json = r#"{"id":"r-1","glucose":[{"time":"2026-03-02T10:00:00Z","mg_dl":142.0}]}"#;
        let z = compress(json);
        assert_eq!(canonical(7, String::new(), Some(&z)).unwrap(), chain::content(7, json));
        assert_eq!(canonical(7, chain::content(7, json), None).unwrap(), chain::content(7, json));
    }

    #[test]
    fn damaged_or_doubled_content_is_an_error_not_a_guess() {
        let z = compress(r#"{"id":"r-1"}"#);
        let cut = &z[..z.len() / 2];
        assert!(canonical(1, String::new(), Some(cut)).unwrap_err().contains("does not decompress"));
        assert!(canonical(1, "{}".into(), Some(&z)).unwrap_err().contains("both"));
    }

    #[test]
    fn a_typical_record_is_several_times_smaller() {
        let json =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/window-typical.json")).unwrap();
        let z = compress(&json);
        assert!(z.len() * 2 < json.len(), "{} of {} bytes", z.len(), json.len());
    }
}

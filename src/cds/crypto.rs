//! jsonwebtoken's cryptography for this process: its RustCrypto provider, except that ECDSA
//! signatures (ES256, ES384) are verified with `ring` (already in the build for rustls), whose
//! P-384 arithmetic is several times faster than the pure-Rust one; the ES384 check was a third
//! of the CDS service's CPU. Installed once, before the first token is checked or signed.

use jsonwebtoken::crypto::{CryptoProvider, JwkUtils, JwtSigner, JwtVerifier};
use jsonwebtoken::errors::{ErrorKind, Result};
use jsonwebtoken::signature::{Error, Verifier};
use jsonwebtoken::{Algorithm, AlgorithmFamily, DecodingKey, EncodingKey};

/// An ECDSA public key (SEC1 uncompressed point) checked by `ring`.
struct RingEcdsa {
    algorithm: Algorithm,
    key: Vec<u8>,
}

impl Verifier<Vec<u8>> for RingEcdsa {
    fn verify(&self, msg: &[u8], signature: &Vec<u8>) -> std::result::Result<(), Error> {
        let alg: &dyn ring::signature::VerificationAlgorithm = match self.algorithm {
            Algorithm::ES384 => &ring::signature::ECDSA_P384_SHA384_FIXED,
            _ => &ring::signature::ECDSA_P256_SHA256_FIXED,
        };
        ring::signature::UnparsedPublicKey::new(alg, &self.key).verify(msg, signature).map_err(|_| Error::new())
    }
}

impl JwtVerifier for RingEcdsa {
    fn algorithm(&self) -> Algorithm {
        self.algorithm
    }
}

fn signer(algorithm: &Algorithm, key: &EncodingKey) -> Result<Box<dyn JwtSigner>> {
    (jsonwebtoken::crypto::rust_crypto::DEFAULT_PROVIDER.signer_factory)(algorithm, key)
}

fn verifier(algorithm: &Algorithm, key: &DecodingKey) -> Result<Box<dyn JwtVerifier>> {
    match algorithm {
        Algorithm::ES256 | Algorithm::ES384 => {
            if key.family() != AlgorithmFamily::Ec {
                return Err(ErrorKind::InvalidKeyFormat.into());
            }
            Ok(Box::new(RingEcdsa { algorithm: *algorithm, key: key.as_bytes().to_vec() }))
        }
        _ => (jsonwebtoken::crypto::rust_crypto::DEFAULT_PROVIDER.verifier_factory)(algorithm, key),
    }
}

static PROVIDER: CryptoProvider =
    CryptoProvider { signer_factory: signer, verifier_factory: verifier, jwk_utils: JwkUtils::new_unimplemented() };

/// Makes this the process's jsonwebtoken provider; later calls do nothing. If jsonwebtoken
/// already chose its default, that one (RustCrypto) stays, which is correct, only slower.
pub fn install() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = PROVIDER.install_default();
    });
}

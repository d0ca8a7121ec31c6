//! Webhook deliveries (docs/WEBHOOKS.md), the pure part: the HMAC-SHA256 signature a
//! receiver checks (RFC 2104 over SHA-256, with the timestamp so a captured delivery cannot
//! be replayed later under a fresh one) and the jittered exponential backoff between
//! attempts.

use sha2::{Digest, Sha256};
use std::time::Duration;

/// HMAC-SHA256 of `message` under `key` (RFC 2104).
pub fn hmac_sha256(key: &[u8], message: &[u8]) -> [u8; 32] {
    const BLOCK: usize = 64;
    let mut k = [0u8; BLOCK];
    if key.len() > BLOCK {
        k[..32].copy_from_slice(&Sha256::digest(key));
    } else {
        k[..key.len()].copy_from_slice(key);
    }
    let pad = |byte: u8| -> [u8; BLOCK] {
        let mut p = [0u8; BLOCK];
        for (o, i) in p.iter_mut().zip(k.iter()) {
            *o = i ^ byte;
        }
        p
    };
    let inner = Sha256::new()
        .chain_update(pad(0x36))
        .chain_update(message)
        .finalize();
    Sha256::new()
        .chain_update(pad(0x5c))
        .chain_update(inner)
        .finalize()
        .into()
}

/// The `X-Pvfleet-Signature` of a delivery: `sha256=` and the hex HMAC-SHA256, under the
/// webhook's secret, of the `X-Pvfleet-Timestamp` value, a `.`, and the body.
pub fn signature(secret: &str, timestamp: i64, body: &[u8]) -> String {
    let mut message = format!("{timestamp}.").into_bytes();
    message.extend_from_slice(body);
    let mac = hmac_sha256(secret.as_bytes(), &message);
    let hex: String = mac.iter().map(|b| format!("{b:02x}")).collect();
    format!("sha256={hex}")
}

/// The wait before attempt `attempts + 1` after `attempts` failed ones: `base × 2^(attempts−1)`,
/// at most `max`, scaled by `jitter` in [0.5, 1.5) (`jitter_unit` uniform in [0, 1)), so
/// that deliveries failing together do not retry together.
pub fn backoff(attempts: u32, base: Duration, max: Duration, jitter_unit: f64) -> Duration {
    let exp = attempts.saturating_sub(1).min(30);
    let plain = base.saturating_mul(1u32 << exp).min(max);
    plain.mul_f64(0.5 + jitter_unit.clamp(0.0, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(b: &[u8]) -> String {
        b.iter().map(|x| format!("{x:02x}")).collect()
    }

    #[test]
    fn hmac_matches_rfc_4231() {
        // Test cases 1, 2 and 6 (a key longer than the block).
        assert_eq!(
            hex(&hmac_sha256(&[0x0b; 20], b"Hi There")),
            "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"
        );
        assert_eq!(
            hex(&hmac_sha256(b"Jefe", b"what do ya want for nothing?")),
            "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
        );
        assert_eq!(
            hex(&hmac_sha256(
                &[0xaa; 131],
                b"Test Using Larger Than Block-Size Key - Hash Key First"
            )),
            "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54"
        );
    }

    #[test]
    fn the_signature_covers_timestamp_and_body() {
        let s = signature("s3cret", 1_765_000_000, b"{\"a\":1}");
        assert!(s.starts_with("sha256=") && s.len() == 7 + 64);
        assert_ne!(s, signature("s3cret", 1_765_000_001, b"{\"a\":1}"));
        assert_ne!(s, signature("s3cret", 1_765_000_000, b"{\"a\":2}"));
        assert_ne!(s, signature("other", 1_765_000_000, b"{\"a\":1}"));
    }

    #[test]
    fn backoff_doubles_within_its_jitter_and_stops_at_the_cap() {
        let (base, max) = (Duration::from_secs(1), Duration::from_secs(3600));
        assert_eq!(backoff(1, base, max, 0.5), Duration::from_secs(1));
        assert_eq!(backoff(4, base, max, 0.5), Duration::from_secs(8));
        assert_eq!(backoff(4, base, max, 0.0), Duration::from_secs(4));
        assert!(backoff(4, base, max, 0.999) < Duration::from_secs(12));
        assert_eq!(backoff(40, base, max, 0.5), max);
        assert_eq!(backoff(0, base, max, 0.5), base);
    }
}

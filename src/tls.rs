//! TLS for the service's own HTTPS listener and for its link to the MQTT broker (rustls
//! with the ring provider, as the onboard publishers use).
//!
//! Certificates and keys are PEM files. Every file is checked when the configuration is
//! resolved, so a missing, unreadable, mismatched, expired or not-yet-valid certificate
//! stops the service at start with one line naming the file; the HTTPS certificate is read
//! again on SIGHUP ([`ReloadableTls::reload`]), and a renewal that does not load keeps the
//! certificate in use (connections already open are never touched).

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::server::WebPkiClientVerifier;
use rustls::{RootCertStore, ServerConfig};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

/// Why TLS material could not be used.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file holds no PEM certificate, or no PEM private key.
    #[error("{path}: holds no PEM {what}")]
    Missing {
        /// The file.
        path: PathBuf,
        /// `certificate` or `private key`.
        what: &'static str,
    },
    /// A certificate is outside its validity period (or its dates do not read).
    #[error("{path}: {message}")]
    Validity {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the dates.
        message: String,
    },
    /// rustls refused the material (a key that does not match its certificate, a CA that
    /// is no CA).
    #[error("{path}: {message}")]
    Refused {
        /// The file.
        path: PathBuf,
        /// rustls' reason.
        message: String,
    },
}

/// The PEM files of the HTTPS listener.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerTlsFiles {
    /// The certificate chain, leaf first.
    pub cert_file: PathBuf,
    /// Its private key (PKCS#8, PKCS#1 or SEC1).
    pub key_file: PathBuf,
    /// CA certificates whose client certificates UAVs may present; with it set, reports
    /// are accepted only over connections with such a certificate (bearer tokens still
    /// apply).
    pub client_ca_file: Option<PathBuf>,
}

/// Reads every certificate of a PEM file (at least one).
pub fn read_certs(path: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let bytes = std::fs::read(path).map_err(|source| TlsError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&bytes)
        .filter_map(Result::ok)
        .collect();
    if certs.is_empty() {
        return Err(TlsError::Missing {
            path: path.to_path_buf(),
            what: "certificate",
        });
    }
    Ok(certs)
}

/// Reads the private key of a PEM file.
pub fn read_key(path: &Path) -> Result<PrivateKeyDer<'static>, TlsError> {
    let bytes = std::fs::read(path).map_err(|source| TlsError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    PrivateKeyDer::from_pem_slice(&bytes).map_err(|_| TlsError::Missing {
        path: path.to_path_buf(),
        what: "private key",
    })
}

/// Refuses a certificate outside its validity period at `now` (Unix seconds).
pub fn check_validity(path: &Path, cert: &[u8], now: i64) -> Result<(), TlsError> {
    let bad = |message: String| TlsError::Validity {
        path: path.to_path_buf(),
        message,
    };
    let (not_before, not_after) = der::validity(cert)
        .ok_or_else(|| bad("the certificate's validity does not read".into()))?;
    let date = |t: i64| {
        chrono::DateTime::from_timestamp(t, 0)
            .map(|d| d.format("%Y-%m-%d %H:%M:%S UTC").to_string())
            .unwrap_or_else(|| t.to_string())
    };
    if now > not_after {
        return Err(bad(format!(
            "the certificate expired on {}",
            date(not_after)
        )));
    }
    if now < not_before {
        return Err(bad(format!(
            "the certificate is not valid before {}",
            date(not_before)
        )));
    }
    Ok(())
}

/// The crypto provider every configuration here is built with (ring: see
/// [`crate::install_tls_provider`]).
fn ring() -> Arc<rustls::crypto::CryptoProvider> {
    #[allow(deprecated)]
    Arc::new(rustls::crypto::ring::default_provider())
}

fn now() -> i64 {
    chrono::Utc::now().timestamp()
}

/// Reads certificates and refuses any outside its validity period.
fn valid_certs(path: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let certs = read_certs(path)?;
    for c in &certs {
        check_validity(path, c, now())?;
    }
    Ok(certs)
}

/// A root store of the CA certificates in `path`.
fn roots(path: &Path) -> Result<RootCertStore, TlsError> {
    let mut roots = RootCertStore::empty();
    for c in valid_certs(path)? {
        roots.add(c).map_err(|e| TlsError::Refused {
            path: path.to_path_buf(),
            message: format!("not a usable CA certificate: {e}"),
        })?;
    }
    Ok(roots)
}

/// The listener's rustls configuration from its files (HTTP/1.1 by ALPN).
pub fn server_config(files: &ServerTlsFiles) -> Result<Arc<ServerConfig>, TlsError> {
    let certs = valid_certs(&files.cert_file)?;
    let key = read_key(&files.key_file)?;
    let refused = |path: &Path, e: rustls::Error| TlsError::Refused {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let builder = ServerConfig::builder_with_provider(ring())
        .with_safe_default_protocol_versions()
        .map_err(|e| refused(&files.cert_file, e))?;
    let builder = match &files.client_ca_file {
        None => builder.with_no_client_auth(),
        Some(ca) => {
            // Dashboards and pollers connect without one: the certificate is required for
            // report ingest only, where the API checks it.
            let verifier =
                WebPkiClientVerifier::builder_with_provider(Arc::new(roots(ca)?), ring())
                    .allow_unauthenticated()
                    .build()
                    .map_err(|e| TlsError::Refused {
                        path: ca.clone(),
                        message: e.to_string(),
                    })?;
            builder.with_client_cert_verifier(verifier)
        }
    };
    let mut config = builder
        .with_single_cert(certs, key)
        .map_err(|e| TlsError::Refused {
            path: files.key_file.clone(),
            message: format!(
                "does not fit the certificate in {}: {e}",
                files.cert_file.display()
            ),
        })?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(config))
}

/// The listener's TLS configuration, replaced whole by a reload (a connection keeps the
/// configuration it was accepted with).
#[derive(Debug)]
pub struct ReloadableTls {
    files: ServerTlsFiles,
    current: RwLock<Arc<ServerConfig>>,
}

impl ReloadableTls {
    /// Loads the files.
    pub fn load(files: ServerTlsFiles) -> Result<ReloadableTls, TlsError> {
        let current = RwLock::new(server_config(&files)?);
        Ok(ReloadableTls { files, current })
    }

    /// The acceptor for the next connection.
    pub fn acceptor(&self) -> tokio_rustls::TlsAcceptor {
        tokio_rustls::TlsAcceptor::from(self.current.read().expect("tls lock").clone())
    }

    /// Reads the files again; on failure the configuration in use stays.
    pub fn reload(&self) -> Result<(), TlsError> {
        let fresh = server_config(&self.files)?;
        *self.current.write().expect("tls lock") = fresh;
        Ok(())
    }

    /// The files.
    pub fn files(&self) -> &ServerTlsFiles {
        &self.files
    }
}

/// What a request's connection proved about its client (a request extension).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionTls {
    /// The client presented a certificate that `tls_client_ca_file` verifies.
    pub client_certificate: bool,
}

/// TLS of the service's broker link (`mqtts://`): a private CA, a client certificate.
#[derive(Clone, PartialEq, Eq)]
pub struct MqttTls {
    /// PEM of the CA certificates to trust instead of the system's roots.
    pub ca_pem: Option<Vec<u8>>,
    /// PEM of a client certificate and its key, for brokers that require one.
    pub client: Option<(Vec<u8>, Vec<u8>)>,
}

impl std::fmt::Debug for MqttTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MqttTls")
            .field("ca_pem", &self.ca_pem.as_ref().map(|p| p.len()))
            .field("client", &self.client.as_ref().map(|_| "cert + key"))
            .finish()
    }
}

impl MqttTls {
    /// Reads and checks the files: every CA certificate and the client certificate in its
    /// validity period, the client key fitting its certificate.
    pub fn load(
        ca_file: Option<&Path>,
        client_cert_file: Option<&Path>,
        client_key_file: Option<&Path>,
    ) -> Result<MqttTls, TlsError> {
        let read = |p: &Path| {
            std::fs::read(p).map_err(|source| TlsError::Read {
                path: p.to_path_buf(),
                source,
            })
        };
        let ca_pem = match ca_file {
            Some(p) => {
                roots(p)?;
                Some(read(p)?)
            }
            None => None,
        };
        let client = match (client_cert_file, client_key_file) {
            (None, None) => None,
            (Some(c), Some(k)) => {
                let certs = valid_certs(c)?;
                let key = read_key(k)?;
                rustls::ClientConfig::builder_with_provider(ring())
                    .with_safe_default_protocol_versions()
                    .map_err(|e| TlsError::Refused {
                        path: c.to_path_buf(),
                        message: e.to_string(),
                    })?
                    .with_root_certificates(RootCertStore::empty())
                    .with_client_auth_cert(certs, key)
                    .map_err(|e| TlsError::Refused {
                        path: k.to_path_buf(),
                        message: format!("does not fit the certificate in {}: {e}", c.display()),
                    })?;
                Some((read(c)?, read(k)?))
            }
            (Some(c), None) | (None, Some(c)) => {
                return Err(TlsError::Missing {
                    path: c.to_path_buf(),
                    what: "pair: a client certificate needs its key (both files, or neither)",
                })
            }
        };
        Ok(MqttTls { ca_pem, client })
    }

    /// The rumqttc transport: the private CA, or the system's roots (Debian's
    /// `ca-certificates` bundle where a client certificate goes with them).
    pub fn transport(&self) -> rumqttc::Transport {
        match (&self.ca_pem, &self.client) {
            (Some(ca), client) => rumqttc::Transport::tls(ca.clone(), client.clone(), None),
            (None, None) => rumqttc::Transport::tls_with_default_config(),
            (None, Some(client)) => {
                let bundle = [
                    "/etc/ssl/certs/ca-certificates.crt",
                    "/etc/pki/tls/certs/ca-bundle.crt",
                ]
                .iter()
                .find_map(|p| std::fs::read(p).ok())
                .unwrap_or_default();
                rumqttc::Transport::tls(bundle, Some(client.clone()), None)
            }
        }
    }
}

/// Just enough DER to read an X.509 certificate's validity (RFC 5280 §4.1).
mod der {
    /// One element: its tag, its contents and what follows it.
    fn element(b: &[u8]) -> Option<(u8, &[u8], &[u8])> {
        let tag = *b.first()?;
        let first = *b.get(1)? as usize;
        let (start, len) = if first < 0x80 {
            (2, first)
        } else {
            let n = first & 0x7f;
            if n == 0 || n > 4 {
                return None;
            }
            let mut len = 0usize;
            for i in 0..n {
                len = (len << 8) | *b.get(2 + i)? as usize;
            }
            (2 + n, len)
        };
        let end = start.checked_add(len)?;
        Some((tag, b.get(start..end)?, b.get(end..)?))
    }

    fn sequence(b: &[u8]) -> Option<&[u8]> {
        let (tag, contents, _) = element(b)?;
        (tag == 0x30).then_some(contents)
    }

    fn skip(b: &[u8]) -> Option<&[u8]> {
        element(b).map(|e| e.2)
    }

    /// UTCTime (`YYMMDDHHMMSSZ`) or GeneralizedTime (`YYYYMMDDHHMMSSZ`) as Unix seconds.
    fn time(tag: u8, contents: &[u8]) -> Option<i64> {
        let s = std::str::from_utf8(contents).ok()?.strip_suffix('Z')?;
        let (year, rest) = match tag {
            0x17 => {
                let yy: i32 = s.get(0..2)?.parse().ok()?;
                (if yy >= 50 { 1900 + yy } else { 2000 + yy }, s.get(2..)?)
            }
            0x18 => (s.get(0..4)?.parse().ok()?, s.get(4..)?),
            _ => return None,
        };
        if rest.len() != 10 || !rest.bytes().all(|c| c.is_ascii_digit()) {
            return None;
        }
        let n = |i: usize| rest[i..i + 2].parse::<u32>().ok();
        chrono::NaiveDate::from_ymd_opt(year, n(0)?, n(2)?)?
            .and_hms_opt(n(4)?, n(6)?, n(8)?)
            .map(|t| t.and_utc().timestamp())
    }

    /// `(notBefore, notAfter)` of a DER certificate, Unix seconds.
    pub fn validity(cert: &[u8]) -> Option<(i64, i64)> {
        let tbs = sequence(sequence(cert)?)?;
        let mut rest = tbs;
        if rest.first() == Some(&0xA0) {
            rest = skip(rest)?; // version
        }
        rest = skip(rest)?; // serialNumber
        rest = skip(rest)?; // signature
        rest = skip(rest)?; // issuer
        let validity = sequence(rest)?;
        let (t0, nb, after) = element(validity)?;
        let (t1, na, _) = element(after)?;
        Some((time(t0, nb)?, time(t1, na)?))
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn both_time_forms_read() {
            assert_eq!(time(0x17, b"700101000000Z"), Some(0));
            assert_eq!(time(0x17, b"491231235959Z"), Some(2524607999));
            assert_eq!(time(0x18, b"20500101000000Z"), Some(2524608000));
            assert_eq!(time(0x17, b"7001010000Z"), None);
            assert_eq!(time(0x17, b"701301000000Z"), None);
            assert_eq!(time(0x04, b"700101000000Z"), None);
        }

        #[test]
        fn truncated_or_foreign_der_is_none_not_a_panic() {
            assert_eq!(validity(&[]), None);
            assert_eq!(validity(&[0x30, 0x82, 0xff]), None);
            assert_eq!(validity(&[0x30, 0x03, 0x30, 0x01, 0x02]), None);
            assert_eq!(validity(&[0x04, 0x00]), None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A self-signed certificate made by `openssl req -x509 -days 1` (its README says
    /// how), for the validity reading.
    const CERT: &str = include_str!("../tests/data/tls/one-day.pem");

    #[test]
    fn a_certificate_reads_its_dates_and_is_refused_outside_them() {
        let der: Vec<_> = CertificateDer::pem_slice_iter(CERT.as_bytes())
            .map(Result::unwrap)
            .collect();
        let (nb, na) = der::validity(&der[0]).unwrap();
        assert_eq!(na - nb, 86_400);
        let p = Path::new("one-day.pem");
        assert!(check_validity(p, &der[0], nb + 10).is_ok());
        let e = check_validity(p, &der[0], na + 1).unwrap_err().to_string();
        assert!(
            e.starts_with("one-day.pem: the certificate expired on 20"),
            "{e}"
        );
        let e = check_validity(p, &der[0], nb - 1).unwrap_err().to_string();
        assert!(e.contains("not valid before"), "{e}");
    }

    #[test]
    fn files_without_pem_are_named() {
        let dir = std::env::temp_dir().join(format!("pvfleet-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not a certificate").unwrap();
        let e = read_certs(&junk).unwrap_err().to_string();
        assert!(e.ends_with("junk.pem: holds no PEM certificate"), "{e}");
        let e = read_key(&junk).unwrap_err().to_string();
        assert!(e.ends_with("junk.pem: holds no PEM private key"), "{e}");
        let e = read_certs(&dir.join("absent.pem")).unwrap_err().to_string();
        assert!(e.contains("absent.pem: No such file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

//! TLS for the listeners (rustls, ring provider): one certificate chain and key in PEM,
//! ALPN `h2` + `http/1.1` on HTTP and `h2` on gRPC.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::TlsAcceptor;

/// TLS acceptors for the HTTP and the gRPC listeners.
pub struct TlsAcceptors {
    pub http: TlsAcceptor,
    pub grpc: TlsAcceptor,
}

/// Loads `cert` (PEM chain, leaf first) and `key` (PEM PKCS#8, PKCS#1 or SEC1).
pub fn load(cert: &Path, key: &Path) -> anyhow::Result<TlsAcceptors> {
    let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert)
        .with_context(|| format!("cannot read TLS certificate {}", cert.display()))?
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: not a PEM certificate chain", cert.display()))?;
    if chain.is_empty() {
        anyhow::bail!("{}: no certificate in the file", cert.display());
    }
    let (cert_path, key_path) = (cert, key);
    let key = PrivateKeyDer::from_pem_file(key)
        .with_context(|| format!("cannot read a PEM private key from {}", key.display()))?;
    // ring rather than aws-lc-rs: it builds without cmake or a C++ toolchain. rustls 0.23.48
    // deprecates it for lacking post-quantum key exchange; classical TLS 1.2/1.3 is what it
    // gives us, which is what robot clients negotiate today.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = |alpn: &[&[u8]]| -> anyhow::Result<TlsAcceptor> {
        let mut c = rustls::ServerConfig::builder_with_provider(provider.clone())
            .with_safe_default_protocol_versions()?
            .with_no_client_auth()
            .with_single_cert(chain.clone(), key.clone_key())
            .with_context(|| {
                format!(
                    "the TLS certificate {} and key {} do not form a usable pair",
                    cert_path.display(),
                    key_path.display()
                )
            })?;
        c.alpn_protocols = alpn.iter().map(|p| p.to_vec()).collect();
        Ok(TlsAcceptor::from(Arc::new(c)))
    };
    Ok(TlsAcceptors {
        http: config(&[b"h2", b"http/1.1"])?,
        grpc: config(&[b"h2"])?,
    })
}

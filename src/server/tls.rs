//! TLS for the listeners (rustls, ring provider): one certificate chain and key in PEM,
//! ALPN `h2` + `http/1.1` on HTTP and `h2` on gRPC; optionally client certificates
//! (mutual TLS), verified against a CA by rustls's WebPKI verifier, their subject's common
//! name taken as the client's name.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::server::WebPkiClientVerifier;
use rustls::server::danger::ClientCertVerifier;
use tokio_rustls::TlsAcceptor;

/// TLS acceptors for the HTTP and the gRPC listeners.
pub struct TlsAcceptors {
    pub http: TlsAcceptor,
    pub grpc: TlsAcceptor,
}

/// Client certificates (`--tls-client-ca`, `--tls-client-auth`).
#[derive(Debug, Clone)]
pub struct ClientAuth {
    /// The CA certificates (PEM) a client certificate must chain to.
    pub ca: std::path::PathBuf,
    /// Whether a connection without a certificate is refused in the handshake.
    pub required: bool,
}

fn read_chain(path: &Path, what: &str) -> anyhow::Result<Vec<CertificateDer<'static>>> {
    let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(path)
        .with_context(|| format!("cannot read {what} {}", path.display()))?
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: not a PEM certificate chain", path.display()))?;
    if chain.is_empty() {
        anyhow::bail!("{}: no certificate in the file", path.display());
    }
    Ok(chain)
}

fn client_verifier(
    auth: &ClientAuth,
    provider: Arc<rustls::crypto::CryptoProvider>,
) -> anyhow::Result<Arc<dyn ClientCertVerifier>> {
    let mut roots = rustls::RootCertStore::empty();
    for ca in read_chain(&auth.ca, "the client CA")? {
        roots
            .add(ca)
            .with_context(|| format!("{}: not a usable CA certificate", auth.ca.display()))?;
    }
    let builder = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider);
    let builder = match auth.required {
        true => builder,
        false => builder.allow_unauthenticated(),
    };
    builder
        .build()
        .with_context(|| format!("{}: no client verifier from it", auth.ca.display()))
}

/// The client's name from its verified certificate (DER): the subject's common name, or the
/// whole subject when it has none.
pub fn subject_name(cert: &[u8]) -> Option<Arc<str>> {
    let (_, cert) = x509_parser::parse_x509_certificate(cert).ok()?;
    let subject = cert.subject();
    let name = match subject.iter_common_name().next() {
        Some(cn) => cn.as_str().ok()?.to_string(),
        None => subject.to_string(),
    };
    (!name.is_empty()).then(|| name.into())
}

/// Loads `cert` (PEM chain, leaf first) and `key` (PEM PKCS#8, PKCS#1 or SEC1), and the
/// client CA when client certificates are asked for.
pub fn load(cert: &Path, key: &Path, client: Option<&ClientAuth>) -> anyhow::Result<TlsAcceptors> {
    let chain = read_chain(cert, "TLS certificate")?;
    let (cert_path, key_path) = (cert, key);
    let key = PrivateKeyDer::from_pem_file(key)
        .with_context(|| format!("cannot read a PEM private key from {}", key.display()))?;
    // ring rather than aws-lc-rs: it builds without cmake or a C++ toolchain. rustls 0.23.48
    // deprecates it for lacking post-quantum key exchange; classical TLS 1.2/1.3 is what it
    // gives us, which is what robot clients negotiate today.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let verifier = client
        .map(|c| client_verifier(c, provider.clone()))
        .transpose()?;
    let config = |alpn: &[&[u8]]| -> anyhow::Result<TlsAcceptor> {
        let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
            .with_safe_default_protocol_versions()?;
        let builder = match &verifier {
            Some(v) => builder.with_client_cert_verifier(v.clone()),
            None => builder.with_no_client_auth(),
        };
        let mut c = builder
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

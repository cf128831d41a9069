//! Access control, shared by every transport that carries a key (HTTP, gRPC): named API
//! keys and client certificates with scopes, from `--api-key` (one key, every scope) and
//! `--api-keys-file` (re-read on SIGHUP and `/admin/reload`). Keys are compared as SHA-256
//! digests in constant time; a caller is known by its entry's name (or, without keys, its
//! certificate's), never by the key.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use anyhow::Context as _;
use serde::Deserialize;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use super::fair::Limits;
use crate::error::{Result, SeaError};

/// What a key may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    /// Predictions and reading model metadata (native API, OIP inference and metadata).
    Predict,
    /// Loading, unloading and reloading models (`/admin/reload`, OIP repository control).
    Models,
    /// `/metrics` under `--protect-metrics`.
    Metrics,
}

impl Scope {
    const ALL: [Scope; 3] = [Scope::Predict, Scope::Models, Scope::Metrics];

    fn name(self) -> &'static str {
        match self {
            Scope::Predict => "predict",
            Scope::Models => "models",
            Scope::Metrics => "metrics",
        }
    }
}

/// A client certificate verified in the TLS handshake (mutual TLS): its subject's common name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClientCertificate(pub Arc<str>);

/// The name `--api-key`'s key goes by.
pub const SHORTHAND_NAME: &str = "api-key";

/// How an entry's caller proves who it is.
#[derive(Debug, PartialEq, Eq)]
enum Credential {
    /// A bearer key, by its SHA-256.
    Key([u8; 32]),
    /// A verified client certificate, by its subject's common name.
    Certificate(String),
}

/// One named caller: its credential, its scopes and its own fair-share limits.
#[derive(Debug)]
struct Entry {
    name: Arc<str>,
    credential: Credential,
    scopes: Vec<Scope>,
    limits: Limits,
    priority: Option<u8>,
}

/// Who a request comes from, once checked: its entry's name, limits and priority ceiling.
#[derive(Debug, Clone)]
pub struct Caller {
    pub name: Arc<str>,
    pub limits: Limits,
    /// The highest priority level its requests may have (none: any).
    pub priority: Option<u8>,
}

/// The highest priority level a request's caller may use, put on the request by the edge's
/// key check (HTTP and gRPC request extensions) for the handlers' `Ask`.
#[derive(Debug, Clone, Copy)]
pub struct PriorityCeiling(pub u8);

/// The keys in force (none: everything open).
#[derive(Debug, Default)]
pub struct Keys(Vec<Entry>);

/// `--api-keys-file`: `{"keys": [{"name", "key" | "sha256" | "certificate", "scopes",
/// optional "rate", "burst", "max_in_flight", "priority"}]}`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct KeysFile {
    keys: Vec<KeyEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct KeyEntry {
    name: String,
    /// The key itself.
    key: Option<String>,
    /// Or its SHA-256, 64 hex digits, so the file holds no secret.
    sha256: Option<String>,
    /// Or the common name of a client certificate (`--tls-client-ca` verifies it).
    certificate: Option<String>,
    scopes: Vec<Scope>,
    /// Fair-share overrides (`--client-rate`, `--client-burst`, `--client-max-in-flight`).
    rate: Option<f64>,
    burst: Option<u32>,
    max_in_flight: Option<usize>,
    /// The highest priority level the key may use (1 is the highest); requests asking a
    /// higher one, or none, get this one.
    priority: Option<u8>,
}

fn digest(key: &[u8]) -> [u8; 32] {
    Sha256::digest(key).into()
}

impl Keys {
    /// From `--api-key` (every scope) and the keys file's text (`origin` names it in errors).
    fn parse(shorthand: Option<&str>, file: Option<(&str, &Path)>) -> anyhow::Result<Keys> {
        let mut keys = Vec::new();
        if let Some(k) = shorthand.filter(|k| !k.is_empty()) {
            keys.push(Entry {
                name: SHORTHAND_NAME.into(),
                credential: Credential::Key(digest(k.as_bytes())),
                scopes: Scope::ALL.to_vec(),
                limits: Limits::default(),
                priority: None,
            });
        }
        if let Some((text, origin)) = file {
            let parsed: KeysFile = serde_json::from_str(text).map_err(|e| {
                anyhow::anyhow!("{}: not a keys file: {}", origin.display(), redacted(&e))
            })?;
            anyhow::ensure!(
                !parsed.keys.is_empty(),
                "{}: no keys (remove --api-keys-file to serve without authentication)",
                origin.display()
            );
            for e in parsed.keys {
                keys.push(entry(e).with_context(|| format!("{}", origin.display()))?);
            }
        }
        for (i, a) in keys.iter().enumerate() {
            for b in &keys[..i] {
                anyhow::ensure!(a.name != b.name, "key name {:?} is used twice", a.name);
                anyhow::ensure!(
                    a.credential != b.credential,
                    "{:?} and {:?} have the same key or certificate",
                    b.name,
                    a.name
                );
            }
        }
        Ok(Keys(keys))
    }

    /// Whether a key is required.
    pub fn is_set(&self) -> bool {
        !self.0.is_empty()
    }

    /// Whether some entry names a client certificate.
    pub fn has_certificates(&self) -> bool {
        self.0
            .iter()
            .any(|e| matches!(e.credential, Credential::Certificate(_)))
    }

    /// Number of keys.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Checks a caller for `scope`: its `Authorization` value (`Bearer <key>`) when it sends
    /// one, else its verified client certificate. Gives the caller: the entry's name and
    /// limits, or, with no keys configured (everything open), the certificate's name; the
    /// name is recorded on the current request (access log, span), refused or not. Every
    /// key's digest is compared, in constant time.
    pub fn check(
        &self,
        authorization: Option<&str>,
        certificate: Option<&ClientCertificate>,
        scope: Scope,
    ) -> Result<Option<Caller>> {
        if self.0.is_empty() {
            return Ok(certificate.map(|c| {
                crate::telemetry::request::record_caller(c.0.clone());
                Caller {
                    name: c.0.clone(),
                    limits: Limits::default(),
                    priority: None,
                }
            }));
        }
        let bearer = authorization
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim);
        let e = match (bearer, certificate) {
            (Some(given), _) => {
                let given = digest(given.as_bytes());
                let mut found = None;
                for e in &self.0 {
                    if let Credential::Key(d) = &e.credential
                        && bool::from(d.ct_eq(&given))
                    {
                        found = Some(e);
                    }
                }
                found.ok_or_else(|| SeaError::Unauthorized("invalid API key".into()))?
            }
            (None, Some(cert)) => self
                .0
                .iter()
                .find(|e| matches!(&e.credential, Credential::Certificate(cn) if **cn == *cert.0))
                .ok_or_else(|| {
                    SeaError::Forbidden(format!(
                        "client certificate {:?} has no entry in the keys file",
                        cert.0
                    ))
                })?,
            (None, None) => {
                return Err(SeaError::Unauthorized(
                    "missing API key: send `Authorization: Bearer <key>`".into(),
                ));
            }
        };
        // Named on the request before its scope is judged, so a refusal is logged with it.
        crate::telemetry::request::record_caller(e.name.clone());
        if !e.scopes.contains(&scope) {
            return Err(SeaError::Forbidden(format!(
                "key {:?} lacks the {:?} scope",
                e.name,
                scope.name()
            )));
        }
        Ok(Some(Caller {
            name: e.name.clone(),
            limits: e.limits,
            priority: e.priority,
        }))
    }
}

fn entry(e: KeyEntry) -> anyhow::Result<Entry> {
    let name = e.name;
    anyhow::ensure!(
        (1..=64).contains(&name.len())
            && name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b"-_.@".contains(&b)),
        "key name {name:?}: 1 to 64 of A-Z a-z 0-9 - _ . @"
    );
    anyhow::ensure!(!e.scopes.is_empty(), "key {name:?}: no scopes");
    let credential = match (e.key, e.sha256, e.certificate) {
        (Some(k), None, None) if !k.trim().is_empty() => {
            Credential::Key(digest(k.trim().as_bytes()))
        }
        (None, Some(h), None) => {
            Credential::Key(parse_hex(&h).with_context(|| format!("key {name:?}: sha256"))?)
        }
        (None, None, Some(cn)) if !cn.is_empty() => Credential::Certificate(cn),
        _ => anyhow::bail!(
            "key {name:?}: give exactly one of \"key\", \"sha256\" and \"certificate\""
        ),
    };
    let limits = Limits {
        rate: e.rate,
        burst: e.burst,
        max_in_flight: e.max_in_flight,
    };
    limits
        .validate()
        .map_err(|why| anyhow::anyhow!("key {name:?}: {why}"))?;
    if let Some(p) = e.priority {
        anyhow::ensure!(
            (1..=crate::engine::priority::MAX_LEVELS).contains(&p),
            "key {name:?}: priority {p} is not a level (1 is the highest)"
        );
    }
    Ok(Entry {
        name: name.into(),
        credential,
        scopes: e.scopes,
        limits,
        priority: e.priority,
    })
}

fn parse_hex(h: &str) -> anyhow::Result<[u8; 32]> {
    let h = h.trim();
    anyhow::ensure!(
        h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit()),
        "64 hex digits expected"
    );
    let mut out = [0u8; 32];
    for (i, byte) in out.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&h[2 * i..2 * i + 2], 16)?;
    }
    Ok(out)
}

/// serde_json's message without the value it quotes for a wrong type or value (which may be
/// a key written as a number).
fn redacted(e: &serde_json::Error) -> String {
    let message = e.to_string();
    if message.starts_with("invalid type") || message.starts_with("invalid value") {
        format!(
            "a value of the wrong type at line {} column {}",
            e.line(),
            e.column()
        )
    } else {
        message
    }
}

/// The keys in force and where they come from, swapped whole on reload.
#[derive(Default)]
pub struct KeyRing {
    shorthand: Option<String>,
    file: Option<PathBuf>,
    current: RwLock<Arc<Keys>>,
}

/// Without the `--api-key` value.
impl std::fmt::Debug for KeyRing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KeyRing")
            .field("file", &self.file)
            .field("keys", &self.current().len())
            .finish()
    }
}

impl KeyRing {
    /// Reads the keys; an unreadable or invalid file stops start-up.
    pub fn load(shorthand: Option<&str>, file: Option<&Path>) -> anyhow::Result<KeyRing> {
        let ring = KeyRing {
            shorthand: shorthand.map(str::to_string),
            file: file.map(Path::to_path_buf),
            current: RwLock::default(),
        };
        ring.reload()?;
        Ok(ring)
    }

    /// Re-reads the keys file; on any error the keys in force stay. Returns how many keys
    /// are in force.
    pub fn reload(&self) -> anyhow::Result<usize> {
        let text = match &self.file {
            Some(f) => Some(
                std::fs::read_to_string(f)
                    .with_context(|| format!("cannot read the keys file {}", f.display()))?,
            ),
            None => None,
        };
        let origin = self.file.as_deref().unwrap_or(Path::new(""));
        let keys = Keys::parse(
            self.shorthand.as_deref(),
            text.as_deref().map(|t| (t, origin)),
        )?;
        let n = keys.len();
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(keys);
        Ok(n)
    }

    /// Whether keys come from a file (so a reload re-reads something).
    pub fn has_file(&self) -> bool {
        self.file.is_some()
    }

    /// The keys in force now.
    pub fn current(&self) -> Arc<Keys> {
        self.current
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// [`Keys::check`] against the keys in force.
    pub fn check(
        &self,
        authorization: Option<&str>,
        certificate: Option<&ClientCertificate>,
        scope: Scope,
    ) -> Result<Option<Caller>> {
        self.current().check(authorization, certificate, scope)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(file: &str) -> anyhow::Result<Keys> {
        Keys::parse(None, Some((file, Path::new("keys.json"))))
    }

    #[test]
    fn bearer_token_checks() {
        let open = Keys::default();
        assert!(open.check(None, None, Scope::Models).unwrap().is_none());
        let k = Keys::parse(Some("s3cret"), None).unwrap();
        for scope in Scope::ALL {
            let name = k
                .check(Some("Bearer s3cret"), None, scope)
                .unwrap()
                .unwrap()
                .name;
            assert_eq!(&*name, SHORTHAND_NAME);
        }
        for bad in [
            Some("Bearer s3cre"),
            Some("Bearer s3cret2"),
            Some("s3cret"),
            None,
        ] {
            let e = k.check(bad, None, Scope::Predict).unwrap_err();
            assert_eq!(e.code(), "unauthorized", "{bad:?}");
        }
    }

    #[test]
    fn scopes_are_per_key_and_hashed_keys_match_their_key() {
        let robot_hash: String = digest(b"robot-secret")
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        let k = keys(&format!(
            r#"{{"keys": [
                {{"name": "robot-1", "sha256": "{robot_hash}", "scopes": ["predict"]}},
                {{"name": "ops", "key": "ops-secret", "scopes": ["models", "metrics"]}}]}}"#
        ))
        .unwrap();
        let name = k
            .check(Some("Bearer robot-secret"), None, Scope::Predict)
            .unwrap();
        assert_eq!(name.map(|c| c.name).as_deref(), Some("robot-1"));
        let e = k
            .check(Some("Bearer robot-secret"), None, Scope::Models)
            .unwrap_err();
        assert_eq!(e.code(), "forbidden");
        assert!(e.to_string().contains("robot-1") && e.to_string().contains("models"));
        assert!(!e.to_string().contains("robot-secret"), "{e}");
        assert!(
            k.check(Some("Bearer ops-secret"), None, Scope::Metrics)
                .is_ok()
        );
        let e = k
            .check(Some("Bearer ops-secret"), None, Scope::Predict)
            .unwrap_err();
        assert_eq!(e.code(), "forbidden");
        let e = k
            .check(Some("Bearer nobody"), None, Scope::Predict)
            .unwrap_err();
        assert_eq!(e.code(), "unauthorized");
    }

    #[test]
    fn certificates_are_callers_by_their_common_name() {
        let k = keys(
            r#"{"keys": [{"name": "arm", "certificate": "robot-arm-1", "scopes": ["predict"]},
                         {"name": "ops", "key": "ops-secret", "scopes": ["models"]}]}"#,
        )
        .unwrap();
        let arm = ClientCertificate("robot-arm-1".into());
        let name = k.check(None, Some(&arm), Scope::Predict).unwrap();
        assert_eq!(name.map(|c| c.name).as_deref(), Some("arm"));
        let e = k.check(None, Some(&arm), Scope::Models).unwrap_err();
        assert_eq!(e.code(), "forbidden");
        // A key sent beside a certificate is what counts.
        assert!(
            k.check(Some("Bearer ops-secret"), Some(&arm), Scope::Models)
                .is_ok()
        );
        let other = ClientCertificate("robot-arm-2".into());
        let e = k.check(None, Some(&other), Scope::Predict).unwrap_err();
        assert!(
            e.code() == "forbidden" && e.to_string().contains("robot-arm-2"),
            "{e}"
        );
        // Without keys everything is open, and the certificate names the caller.
        let open = Keys::default();
        let name = open.check(None, Some(&other), Scope::Models).unwrap();
        assert_eq!(name.map(|c| c.name).as_deref(), Some("robot-arm-2"));
    }

    #[test]
    fn bad_files_are_refused_by_what_is_wrong() {
        for (file, says) in [
            ("{", "not a keys file"),
            (r#"{"keys": []}"#, "no keys"),
            (
                r#"{"keys": [{"name": "a", "key": 918273, "scopes": ["predict"]}]}"#,
                "wrong type",
            ),
            (
                r#"{"keys": [{"name": "a", "key": "k", "scopes": ["root"]}]}"#,
                "not a keys file",
            ),
            (
                r#"{"keys": [{"name": "a", "key": "k", "scopes": []}]}"#,
                "no scopes",
            ),
            (
                r#"{"keys": [{"name": "a b", "key": "k", "scopes": ["predict"]}]}"#,
                "key name",
            ),
            (
                r#"{"keys": [{"name": "a", "scopes": ["predict"]}]}"#,
                "exactly one",
            ),
            (
                r#"{"keys": [{"name": "a", "key": "k", "sha256": "00", "scopes": ["predict"]}]}"#,
                "exactly one",
            ),
            (
                r#"{"keys": [{"name": "a", "sha256": "xyz", "scopes": ["predict"]}]}"#,
                "64 hex",
            ),
            (
                r#"{"keys": [{"name": "a", "key": "k", "scopes": ["predict"]},
                             {"name": "a", "key": "j", "scopes": ["predict"]}]}"#,
                "used twice",
            ),
            (
                r#"{"keys": [{"name": "a", "key": "k", "scopes": ["predict"]},
                             {"name": "b", "key": "k", "scopes": ["models"]}]}"#,
                "same key or certificate",
            ),
            (
                r#"{"keys": [{"name": "a", "key": "k", "scopes": ["predict"], "limit": 3}]}"#,
                "not a keys file",
            ),
            (
                r#"{"keys": [{"name": "a", "key": "k", "scopes": ["predict"], "rate": 0}]}"#,
                "rate 0",
            ),
        ] {
            let e = format!("{:#}", keys(file).unwrap_err());
            assert!(e.contains(says), "{file}: {e}");
            assert!(
                !e.contains("918273"),
                "the key's value is not repeated: {e}"
            );
            assert!(e.contains("keys.json") || e.contains("used twice") || e.contains("same key"));
        }
    }
}

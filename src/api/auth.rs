//! Optional bearer-token access control, shared by both transports.

use subtle::ConstantTimeEq;

use crate::error::{Result, SeaError};

/// The configured API key (or none: everything open).
#[derive(Clone, Default)]
pub struct ApiKey(Option<Vec<u8>>);

impl ApiKey {
    /// From the `--api-key` setting; an empty key counts as none.
    pub fn new(key: Option<&str>) -> Self {
        ApiKey(key.filter(|k| !k.is_empty()).map(|k| k.as_bytes().to_vec()))
    }

    /// Whether a key is required.
    pub fn is_set(&self) -> bool {
        self.0.is_some()
    }

    /// Checks an `Authorization` header / metadata value (`Bearer <key>`) in constant time.
    pub fn check(&self, authorization: Option<&str>) -> Result<()> {
        let Some(want) = &self.0 else { return Ok(()) };
        let given = authorization
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim);
        match given {
            Some(g) if bool::from(g.as_bytes().ct_eq(want)) => Ok(()),
            Some(_) => Err(SeaError::Unauthorized("invalid API key".into())),
            None => Err(SeaError::Unauthorized(
                "missing API key: send `Authorization: Bearer <key>`".into(),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_token_checks() {
        let open = ApiKey::new(None);
        assert!(open.check(None).is_ok());
        let k = ApiKey::new(Some("s3cret"));
        assert!(k.check(Some("Bearer s3cret")).is_ok());
        assert!(k.check(Some("Bearer s3cre")).is_err());
        assert!(k.check(Some("Bearer s3cret2")).is_err());
        assert!(k.check(Some("s3cret")).is_err());
        assert!(k.check(None).is_err());
    }
}

//! Bearer-token authentication for REST (middleware) and gRPC (interceptor).

/// Checks an `Authorization` header value against the configured tokens. With no tokens
/// configured, everything is allowed. Comparison takes the same time whatever the content.
pub fn authorized(tokens: &[String], header: Option<&str>) -> bool {
    if tokens.is_empty() {
        return true;
    }
    let Some(given) = header.and_then(|h| h.strip_prefix("Bearer ")).map(str::trim) else {
        return false;
    };
    tokens.iter().fold(false, |ok, t| ok | constant_time_eq(t.as_bytes(), given.as_bytes()))
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn authorized_requires_a_configured_bearer_token() {
        let toks = vec!["secret-token-1".to_string()];
        assert!(authorized(&[], None));
        assert!(authorized(&toks, Some("Bearer secret-token-1")));
        assert!(!authorized(&toks, Some("Bearer secret-token-2")));
        assert!(!authorized(&toks, Some("secret-token-1")));
        assert!(!authorized(&toks, Some("Basic secret-token-1")));
        assert!(!authorized(&toks, None));
    }
}

//! Who may call the coordinator: tenants' bearer tokens on the REST API,
//! one worker token in gRPC metadata, and an optional token for `/metrics`.
//!
//! Tokens are compared through their SHA-256 digests in constant time, so
//! neither a token's content nor its length leaks through response timing.

use std::fmt;

use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::error::ApiError;

/// Shortest token accepted: anything shorter is guessable.
pub const MIN_TOKEN_LEN: usize = 16;

/// Why a token configuration was refused at start-up.
#[derive(Debug, Error, PartialEq)]
pub enum AuthConfigError {
    #[error(
        "token entry {0} is not `tenant:token` (one entry a line in a tokens file, or comma-separated in FARM_TOKENS)"
    )]
    Entry(usize),
    #[error("tenant name `{0}` is invalid: use 1 to 64 letters, digits, `-`, `_` or `.`")]
    TenantName(String),
    #[error("a token is shorter than {MIN_TOKEN_LEN} characters or contains whitespace")]
    WeakToken,
    #[error("two entries share one token: every tenant needs its own")]
    DuplicateToken,
    #[error("cannot read tokens file {path}: {message}")]
    File { path: String, message: String },
}

/// A tenant: the owner of jobs and scenes. Without configured tokens every
/// request belongs to [`Tenant::default`] (`default`), which is also the
/// owner of jobs stored before tenants existed.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Tenant(String);

impl Tenant {
    pub fn new(name: &str) -> Result<Tenant, AuthConfigError> {
        let ok = !name.is_empty()
            && name.len() <= 64
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
        if ok {
            Ok(Tenant(name.to_string()))
        } else {
            Err(AuthConfigError::TenantName(name.to_string()))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl Default for Tenant {
    fn default() -> Self {
        Tenant("default".into())
    }
}

impl fmt::Display for Tenant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A secret someone must present. Keeps the token (local workers are handed
/// it) and its digest (what presented tokens are compared with); `Debug`
/// never shows it.
#[derive(Clone)]
pub struct Token {
    /// The token as configured.
    secret: String,
    /// SHA-256 of `secret`.
    digest: [u8; 32],
}

impl Token {
    pub fn new(secret: &str) -> Result<Token, AuthConfigError> {
        if secret.len() < MIN_TOKEN_LEN || secret.chars().any(char::is_whitespace) {
            return Err(AuthConfigError::WeakToken);
        }
        Ok(Token {
            secret: secret.to_string(),
            digest: Sha256::digest(secret.as_bytes()).into(),
        })
    }

    /// The token itself, for a client that must present it.
    pub fn secret(&self) -> &str {
        &self.secret
    }

    /// Whether `presented` is this token, in time independent of both.
    pub fn matches(&self, presented: &str) -> bool {
        let theirs: [u8; 32] = Sha256::digest(presented.as_bytes()).into();
        theirs
            .iter()
            .zip(&self.digest)
            .fold(0u8, |acc, (a, b)| acc | (a ^ b))
            == 0
    }
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Token(<redacted>)")
    }
}

/// The tenants' tokens: each token belongs to one tenant; a tenant may have
/// several (to rotate them without downtime).
#[derive(Clone, Debug, Default)]
pub struct TenantTokens {
    /// Every token with its tenant.
    entries: Vec<(Token, Tenant)>,
}

impl TenantTokens {
    /// Parses `tenant:token` entries separated by newlines or commas; blank
    /// entries and lines starting with `#` are skipped.
    pub fn parse(text: &str) -> Result<TenantTokens, AuthConfigError> {
        let mut entries: Vec<(Token, Tenant)> = Vec::new();
        let items = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.starts_with('#'))
            .flat_map(|l| l.split(','))
            .map(str::trim)
            .filter(|e| !e.is_empty());
        for (i, item) in items.enumerate() {
            let (tenant, secret) = item.split_once(':').ok_or(AuthConfigError::Entry(i + 1))?;
            let token = Token::new(secret.trim())?;
            if entries.iter().any(|(t, _)| t.secret == token.secret) {
                return Err(AuthConfigError::DuplicateToken);
            }
            entries.push((token, Tenant::new(tenant.trim())?));
        }
        Ok(TenantTokens { entries })
    }

    /// Reads [`parse`](Self::parse)'s format from a file.
    pub fn from_file(path: &std::path::Path) -> Result<TenantTokens, AuthConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| AuthConfigError::File {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::parse(&text)
    }

    /// Joins two sets (a file and the environment).
    pub fn merge(mut self, other: TenantTokens) -> Result<TenantTokens, AuthConfigError> {
        for (token, tenant) in other.entries {
            if self.entries.iter().any(|(t, _)| t.secret == token.secret) {
                return Err(AuthConfigError::DuplicateToken);
            }
            self.entries.push((token, tenant));
        }
        Ok(self)
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The tenant `presented` belongs to. Every entry is compared, so the
    /// time taken does not tell which one matched.
    pub fn tenant_of(&self, presented: &str) -> Option<Tenant> {
        let mut found = None;
        for (token, tenant) in &self.entries {
            if token.matches(presented) {
                found = Some(tenant.clone());
            }
        }
        found
    }
}

/// Who may call what. The default is open: everything on loopback works
/// without configuration, as the README's first command expects.
#[derive(Clone, Debug, Default)]
pub struct Access {
    /// REST tokens; empty: the REST API is open and everything belongs to
    /// the `default` tenant.
    pub tenants: TenantTokens,
    /// The token workers present in gRPC metadata; `None`: gRPC is open.
    /// Local workers are given it.
    pub worker_token: Option<Token>,
    /// Bearer token `/metrics` asks for; `None`: `/metrics` is open (a
    /// Prometheus scraper usually has no tenant).
    pub metrics_token: Option<Token>,
}

/// What a request's `Authorization` header holds.
#[derive(Debug, PartialEq, Eq)]
pub enum Presented<'a> {
    /// No header at all.
    Missing,
    /// A header with bytes outside visible ASCII: no token can match it.
    NotAscii,
    /// A header of another scheme (`Basic ...`) or without a token.
    NotBearer,
    /// The token of `Bearer <token>`.
    Bearer(&'a str),
}

/// Reads the `Authorization` header, telling each way it can be wrong.
pub fn presented(headers: &HeaderMap) -> Presented<'_> {
    let Some(value) = headers.get(header::AUTHORIZATION) else {
        return Presented::Missing;
    };
    let Ok(value) = value.to_str() else {
        return Presented::NotAscii;
    };
    match value.split_once(' ') {
        Some((scheme, token))
            if scheme.eq_ignore_ascii_case("bearer") && !token.trim().is_empty() =>
        {
            Presented::Bearer(token.trim())
        }
        _ => Presented::NotBearer,
    }
}

/// The token of an `Authorization: Bearer <token>` header.
pub fn bearer(headers: &HeaderMap) -> Option<&str> {
    match presented(headers) {
        Presented::Bearer(t) => Some(t),
        _ => None,
    }
}

fn unauthorized(message: &str) -> Response {
    let mut r = ApiError::request(StatusCode::UNAUTHORIZED, message).into_response();
    r.headers_mut()
        .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    r
}

/// Middleware of the REST API: finds the caller's tenant from its bearer
/// token (401 without a known one) and hands it to the handlers.
pub async fn require_tenant(
    State(tokens): State<TenantTokens>,
    mut request: Request,
    next: Next,
) -> Response {
    let tenant = if tokens.is_empty() {
        Tenant::default()
    } else {
        match presented(request.headers()) {
            Presented::Missing => {
                return unauthorized(
                    "missing bearer token: send `Authorization: Bearer <token>` with your tenant's token",
                );
            }
            Presented::NotAscii => {
                return unauthorized(
                    "the bearer token is not valid ASCII: tokens are visible ASCII characters; check that the header holds the token your farm administrator gave you",
                );
            }
            Presented::NotBearer => {
                return unauthorized(
                    "the Authorization header is not `Bearer <token>`: send your tenant's token with the Bearer scheme",
                );
            }
            Presented::Bearer(t) => match tokens.tenant_of(t) {
                Some(tenant) => tenant,
                None => {
                    return unauthorized(
                        "unknown bearer token: check the token your farm administrator gave you",
                    );
                }
            },
        }
    };
    request.extensions_mut().insert(tenant);
    next.run(request).await
}

/// Middleware of `/metrics` when it has a token of its own.
pub async fn require_metrics_token(
    State(token): State<Option<Token>>,
    request: Request,
    next: Next,
) -> Response {
    if let Some(token) = &token
        && !bearer(request.headers()).is_some_and(|t| token.matches(t))
    {
        return unauthorized(
            "/metrics needs the metrics bearer token (--metrics-token / FARM_METRICS_TOKEN)",
        );
    }
    next.run(request).await
}

impl<S: Send + Sync> FromRequestParts<S> for Tenant {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        // Only routes behind `require_tenant` take a Tenant; anything else
        // is a routing bug, not the caller's fault.
        parts.extensions.get::<Tenant>().cloned().ok_or_else(|| {
            ApiError::request(
                StatusCode::INTERNAL_SERVER_ERROR,
                "route without authentication asked for a tenant",
            )
        })
    }
}

/// gRPC interceptor: every call must carry `authorization: Bearer <worker
/// token>` when a worker token is configured.
#[derive(Clone)]
pub struct WorkerAuth {
    /// The token to insist on; `None` lets every call through.
    token: Option<Token>,
}

impl WorkerAuth {
    pub fn new(token: Option<Token>) -> Self {
        Self { token }
    }
}

impl tonic::service::Interceptor for WorkerAuth {
    fn call(&mut self, request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        let Some(token) = &self.token else {
            return Ok(request);
        };
        let presented = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split_once(' '))
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, t)| t.trim());
        match presented {
            Some(t) if token.matches(t) => Ok(request),
            Some(_) => Err(tonic::Status::unauthenticated(
                "wrong worker token: start the worker with the farm's --worker-token / FARM_WORKER_TOKEN",
            )),
            None => Err(tonic::Status::unauthenticated(
                "this farm requires a worker token: start the worker with --worker-token / FARM_WORKER_TOKEN",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_token_names_its_tenant() {
        let t = TenantTokens::parse(
            "# studio tokens\nalice:aaaaaaaaaaaaaaaa1\n\nbob:bbbbbbbbbbbbbbbb1, bob:bbbbbbbbbbbbbbbb2",
        )
        .unwrap();
        assert_eq!(t.tenant_of("aaaaaaaaaaaaaaaa1").unwrap().as_str(), "alice");
        assert_eq!(t.tenant_of("bbbbbbbbbbbbbbbb2").unwrap().as_str(), "bob");
        assert_eq!(t.tenant_of("aaaaaaaaaaaaaaaa"), None);
        assert_eq!(t.tenant_of(""), None);
    }

    #[test]
    fn bad_token_configurations_are_refused_with_the_reason() {
        assert_eq!(
            TenantTokens::parse("alice").unwrap_err(),
            AuthConfigError::Entry(1)
        );
        assert_eq!(
            TenantTokens::parse("alice:short").unwrap_err(),
            AuthConfigError::WeakToken
        );
        assert_eq!(
            TenantTokens::parse("a b:cccccccccccccccccc").unwrap_err(),
            AuthConfigError::TenantName("a b".into())
        );
        assert_eq!(
            TenantTokens::parse("a:cccccccccccccccccc\nb:cccccccccccccccccc").unwrap_err(),
            AuthConfigError::DuplicateToken
        );
    }

    #[test]
    fn tokens_never_show_in_debug_output() {
        let t = Token::new("super-secret-token-123").unwrap();
        assert!(!format!("{t:?}").contains("secret-token"));
        assert!(t.matches("super-secret-token-123"));
        assert!(!t.matches("super-secret-token-12"));
    }

    #[test]
    fn bearer_header_is_parsed_case_insensitively() {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, "bearer abc".parse().unwrap());
        assert_eq!(bearer(&h), Some("abc"));
        h.insert(header::AUTHORIZATION, "Basic abc".parse().unwrap());
        assert_eq!(bearer(&h), None);
        assert_eq!(presented(&h), Presented::NotBearer);
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_bytes("Bearer t\u{f6}ken".as_bytes()).unwrap(),
        );
        assert_eq!(presented(&h), Presented::NotAscii);
        h.remove(header::AUTHORIZATION);
        assert_eq!(presented(&h), Presented::Missing);
    }
}

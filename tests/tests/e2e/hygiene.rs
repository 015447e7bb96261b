//! Request hygiene, end to end (issue 31, items 2, 5 and 9): slow clients
//! hold no request permits, idle and dribbling connections are closed at
//! their deadlines, the connection budget evicts idle connections before it
//! refuses anyone, and every error the server emits is JSON that names what
//! to fix. Each test runs a real coordinator with its deadlines set short,
//! and speaks raw HTTP/1.1 where a client library would hide the behaviour.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use farm_coordinator::TenantTokens;
use farm_tests::{Api, InProcessCoordinator, Render};
use reqwest::StatusCode;
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const ALICE: &str = "alice-token-0123456789";
const BOB: &str = "bob-token-0123456789ab";

fn two_tenants(c: &mut farm_coordinator::Config) {
    c.access.tenants = TenantTokens::parse(&format!("alice:{ALICE},bob:{BOB}")).unwrap();
}

fn addr(farm: &InProcessCoordinator) -> String {
    farm.http.trim_start_matches("http://").to_string()
}

/// A raw answer: status, lower-cased head, body.
struct Raw {
    status: u16,
    head: String,
    body: Vec<u8>,
}

impl Raw {
    fn json(&self) -> Result<Value> {
        serde_json::from_slice(&self.body)
            .with_context(|| format!("not JSON: {:?}", String::from_utf8_lossy(&self.body)))
    }
}

/// Writes `request` on a new connection (it should say `connection:
/// close`) and reads the whole answer.
async fn raw(addr: &str, request: &[u8]) -> Result<Raw> {
    let mut s = TcpStream::connect(addr).await?;
    s.write_all(request).await?;
    let mut answer = Vec::new();
    tokio::time::timeout(Duration::from_secs(30), s.read_to_end(&mut answer))
        .await
        .context("no answer within 30 s")??;
    parse(&answer)
}

fn parse(answer: &[u8]) -> Result<Raw> {
    let split = answer
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .with_context(|| format!("no head in {:?}", String::from_utf8_lossy(answer)))?;
    let head = String::from_utf8_lossy(&answer[..split]).to_ascii_lowercase();
    let status = head
        .split_whitespace()
        .nth(1)
        .context("no status")?
        .parse()?;
    Ok(Raw {
        status,
        head,
        body: answer[split + 4..].to_vec(),
    })
}

/// Waits until the peer closes `s` (end of stream or reset), reading and
/// discarding whatever it sends first; fails after `within`.
async fn closed_within(s: &mut TcpStream, within: Duration) -> Result<()> {
    let mut buf = [0u8; 4096];
    tokio::time::timeout(within, async {
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
        }
    })
    .await
    .context("the connection was still open")
}

/// Opens a keep-alive connection and completes one request on it, so that
/// it sits idle between requests.
async fn idle_connection(addr: &str) -> Result<TcpStream> {
    let mut s = TcpStream::connect(addr).await?;
    s.write_all(format!("GET /healthz HTTP/1.1\r\nhost: {addr}\r\n\r\n").as_bytes())
        .await?;
    let mut buf = vec![0u8; 4096];
    let mut got = Vec::new();
    // /healthz's answer is small: its head and body arrive together.
    while !got.windows(4).any(|w| w == b"\r\n\r\n") || !got.ends_with(b"}") {
        let n = s.read(&mut buf).await?;
        if n == 0 {
            bail!("closed before answering");
        }
        got.extend_from_slice(&buf[..n]);
    }
    assert_eq!(parse(&got)?.status, 200);
    Ok(s)
}

/// Starts a job submission whose body never finishes arriving.
async fn slow_submission(addr: &str, token: &str) -> Result<TcpStream> {
    let mut s = TcpStream::connect(addr).await?;
    let body = serde_json::to_vec(&Render::small().job_body())?;
    s.write_all(
        format!(
            "POST /api/v1/jobs HTTP/1.1\r\nhost: {addr}\r\nauthorization: Bearer {token}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
            body.len()
        )
        .as_bytes(),
    )
    .await?;
    s.write_all(&body[..1]).await?;
    Ok(s)
}

#[tokio::test]
async fn slow_bodies_from_one_tenant_leave_every_tenant_served() -> Result<()> {
    // Item 2: the permit was held while a handler awaited its body, so a
    // tenant sending as many slow bodies as there are permits got every
    // other REST call refused with 429.
    let farm = InProcessCoordinator::start(|c| {
        two_tenants(c);
        c.limits.max_concurrent_requests = 4;
        c.limits.max_concurrent_requests_per_tenant = 2;
    })
    .await?;
    let addr = addr(&farm);
    let mut slow = Vec::new();
    for _ in 0..12 {
        slow.push(slow_submission(&addr, ALICE).await?);
    }
    // Every slow request's head is in; give the server a moment to read
    // them all (a request answered meanwhile would prove nothing).
    let bob = Api::with_token(&farm.http, BOB);
    let alice = Api::with_token(&farm.http, ALICE);
    for _ in 0..20 {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let r = bob.client().get(bob.url("/api/v1/jobs")).send().await?;
        assert_eq!(r.status(), StatusCode::OK, "{:?}", r.text().await?);
    }
    bob.submit(&Render::small().job_body()).await?;
    // Nor is Alice locked out of her own farm by her slow uploads.
    let r = alice.client().get(alice.url("/api/v1/jobs")).send().await?;
    assert_eq!(r.status(), StatusCode::OK);
    // The slow requests complete normally once their bodies arrive.
    let body = serde_json::to_vec(&Render::small().job_body())?;
    let mut s = slow.pop().context("a slow request")?;
    s.write_all(&body[1..]).await?;
    let mut answer = vec![0u8; 8192];
    let n = s.read(&mut answer).await?;
    assert!(answer[..n].starts_with(b"HTTP/1.1 201"));
    farm.stop().await
}

#[tokio::test]
async fn a_body_slower_than_the_body_deadline_gets_a_json_408() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| {
        c.limits.body_timeout = Duration::from_millis(300);
    })
    .await?;
    let mut s = slow_submission(&addr(&farm), "unused-when-open").await?;
    let mut answer = Vec::new();
    tokio::time::timeout(Duration::from_secs(10), s.read_to_end(&mut answer))
        .await
        .context("no answer to a stalled body")??;
    let r = parse(&answer)?;
    assert_eq!(r.status, 408, "{}", r.head);
    let error = r.json()?["error"].as_str().unwrap_or_default().to_string();
    assert!(error.contains("did not arrive within 0.3 s"), "{error}");
    farm.stop().await
}

#[tokio::test]
async fn a_tenant_is_bounded_by_its_share_of_the_request_permits() -> Result<()> {
    // Handlers hold their permits only while they run; a tenant past its
    // share gets 429 naming it, while another tenant is still served. An
    // upload that waits for the only import slot holds its permit.
    let farm = InProcessCoordinator::start(|c| {
        two_tenants(c);
        c.limits.max_concurrent_requests_per_tenant = 1;
        c.scheduler.max_concurrent_imports = 1;
    })
    .await?;
    let alice = Api::with_token(&farm.http, ALICE);
    let bob = Api::with_token(&farm.http, BOB);
    // A large OBJ keeps the import slot and the handler busy for a while.
    let mut obj = String::new();
    for i in 0..200_000 {
        let (x, y) = ((i % 1000) as f32, (i / 1000) as f32);
        obj.push_str(&format!(
            "v {x} {y} 0\nv {} {y} 0\nv {x} {} 0\n",
            x + 1.0,
            y + 1.0
        ));
        obj.push_str(&format!("f {} {} {}\n", 3 * i + 1, 3 * i + 2, 3 * i + 3));
    }
    let upload = {
        let alice = alice.clone();
        tokio::spawn(async move {
            alice
                .client()
                .post(alice.url("/api/v1/scenes?name=big.obj"))
                .body(obj)
                .send()
                .await
        })
    };
    let deadline = Instant::now() + Duration::from_secs(30);
    let refused = loop {
        let r = alice.client().get(alice.url("/api/v1/jobs")).send().await?;
        if r.status() == StatusCode::TOO_MANY_REQUESTS {
            break r;
        }
        if upload.is_finished() || Instant::now() > deadline {
            bail!("the upload never held alice's only permit");
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    let v: Value = refused.json().await?;
    assert!(
        v["error"].as_str().unwrap().contains("tenant `alice`"),
        "{v}"
    );
    let r = bob.client().get(bob.url("/api/v1/jobs")).send().await?;
    assert_eq!(r.status(), StatusCode::OK);
    let _ = upload.await?;
    farm.stop().await
}

#[tokio::test]
async fn an_idle_connection_is_closed_after_the_idle_timeout() -> Result<()> {
    // Item 5: idle sockets were never closed.
    let idle = Duration::from_millis(400);
    let farm = InProcessCoordinator::start(|c| c.limits.connections.idle_timeout = idle).await?;
    let mut s = idle_connection(&addr(&farm)).await?;
    let since = Instant::now();
    closed_within(&mut s, Duration::from_secs(10)).await?;
    assert!(since.elapsed() >= idle - Duration::from_millis(50));
    farm.stop().await
}

#[tokio::test]
async fn a_client_dribbling_its_head_is_cut_at_the_header_deadline() -> Result<()> {
    // A byte every 50 ms is activity, but the head must be complete within
    // the header timeout of its first byte.
    let farm = InProcessCoordinator::start(|c| {
        c.limits.connections.header_timeout = Duration::from_millis(500);
    })
    .await?;
    let mut s = TcpStream::connect(addr(&farm)).await?;
    let started = Instant::now();
    s.write_all(b"GET /healthz HTTP/1.1\r\nx-slow: ").await?;
    let dribble = async {
        while s.write_all(b"a").await.is_ok() {
            tokio::time::sleep(Duration::from_millis(50)).await;
            if started.elapsed() > Duration::from_secs(10) {
                return false;
            }
        }
        true
    };
    assert!(dribble.await, "still open after 10 s of dribbling");
    assert!(started.elapsed() >= Duration::from_millis(450));
    // A connection that sends nothing at all is cut at the same deadline.
    let mut silent = TcpStream::connect(addr(&farm)).await?;
    closed_within(&mut silent, Duration::from_secs(10)).await?;
    farm.stop().await
}

#[tokio::test]
async fn a_full_connection_budget_evicts_idle_connections_then_refuses_with_json_503() -> Result<()>
{
    // Item 5: under a 256-descriptor limit, 300 idle connections stopped
    // all new connections. The budget (8 here) stays below the descriptor
    // limit, and idle connections make room for new ones.
    let farm =
        InProcessCoordinator::start(|c| c.limits.connections.max_connections = Some(8)).await?;
    let addr = addr(&farm);
    let mut idle = Vec::new();
    for _ in 0..8 {
        idle.push(idle_connection(&addr).await?);
    }
    let r = raw(
        &addr,
        b"GET /api/v1/jobs HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n",
    )
    .await?;
    assert_eq!(r.status, 200, "a new client was refused for idle ones");
    let mut evicted = 0;
    for s in &mut idle {
        if closed_within(s, Duration::from_millis(200)).await.is_ok() {
            evicted += 1;
        }
    }
    assert!(evicted >= 1, "no idle connection was evicted");
    // Connections in the middle of a request are not evicted: with all
    // eight sending heads, a ninth is refused with a JSON 503.
    let mut busy = Vec::new();
    for _ in 0..8 {
        let mut s = TcpStream::connect(&addr).await?;
        s.write_all(b"GET /healthz HTTP/1.1\r\nx-slow: ").await?;
        busy.push(s);
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    let refused = loop {
        let r = raw(
            &addr,
            b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n",
        )
        .await?;
        if r.status == 503 {
            break r;
        }
        // Idle connections left over from before are evicted first.
        if Instant::now() > deadline {
            bail!("never refused; last status {}", r.status);
        }
    };
    assert!(refused.head.contains("retry-after"), "{}", refused.head);
    let error = refused.json()?["error"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert!(error.contains("connections in use"), "{error}");
    drop(busy);
    farm.stop().await
}

#[tokio::test]
async fn a_header_over_the_limit_gets_a_json_431() -> Result<()> {
    // Item 9: a 1 MB header got hyper's 431 with an empty body.
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let big = "a".repeat(1_000_000);
    let r = raw(
        &addr(&farm),
        format!(
            "GET /api/v1/jobs HTTP/1.1\r\nhost: x\r\nx-big: {big}\r\nconnection: close\r\n\r\n"
        )
        .as_bytes(),
    )
    .await?;
    assert_eq!(r.status, 431);
    assert!(
        r.head.contains("content-type: application/json"),
        "{}",
        r.head
    );
    let error = r.json()?["error"].as_str().unwrap_or_default().to_string();
    assert!(error.contains("at most 65536 bytes"), "{error}");
    farm.stop().await
}

#[tokio::test]
async fn a_path_that_is_not_utf8_gets_a_json_400() -> Result<()> {
    // Item 9: `/jobs/%FF` answered 400 in text/plain.
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let api = farm.api();
    for path in ["/api/v1/jobs/%FF", "/api/v1/jobs/%FF/image.png?exposure=x"] {
        let r = api.client().get(api.url(path)).send().await?;
        assert_eq!(r.status(), StatusCode::BAD_REQUEST, "{path}");
        let v: Value = r
            .json()
            .await
            .with_context(|| format!("{path}: not JSON"))?;
        assert!(v["error"].as_str().is_some_and(|e| !e.is_empty()), "{v}");
    }
    farm.stop().await
}

async fn refusal(api: &Api, body: Value) -> Result<(StatusCode, String)> {
    let r = api
        .client()
        .post(api.url("/api/v1/jobs"))
        .json(&body)
        .send()
        .await?;
    let status = r.status();
    let v: Value = r.json().await?;
    Ok((status, v["error"].as_str().unwrap_or_default().to_string()))
}

#[tokio::test]
async fn integers_out_of_range_are_named_as_integers_and_seeds_fit_json() -> Result<()> {
    // Item 9: `width: 2^64` was called "floating point 1.84e19", and a
    // seed of 2^64 - 1 was echoed back beyond what JSON clients hold.
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let api = farm.api();
    let mut body = Render::small().job_body();
    body["width"] = serde_json::from_str("18446744073709551616")?;
    let (status, error) = refusal(&api, body.clone()).await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        error.starts_with("width must be an integer between 1 and 16384"),
        "{error}"
    );
    body["width"] = json!(-3);
    let (_, error) = refusal(&api, body).await?;
    assert!(error.starts_with("width must be an integer"), "{error}");

    let mut body = Render::small().job_body();
    body["seed"] = json!(u64::MAX);
    let (status, error) = refusal(&api, body.clone()).await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(error.contains("9007199254740991"), "{error}");
    // The largest allowed seed comes back exactly as sent.
    body["seed"] = json!(9_007_199_254_740_991_u64);
    let job = api.submit(&body).await?;
    assert_eq!(job["seed"], json!(9_007_199_254_740_991_u64));
    farm.stop().await
}

#[tokio::test]
async fn a_bearer_token_that_is_not_ascii_is_named_as_such() -> Result<()> {
    // Item 9: it was reported as "missing bearer token".
    let farm = InProcessCoordinator::start(two_tenants).await?;
    let api = farm.api();
    let r = api
        .client()
        .get(api.url("/api/v1/jobs"))
        .header(
            "authorization",
            reqwest::header::HeaderValue::from_bytes("Bearer t\u{f6}ken".as_bytes())?,
        )
        .send()
        .await?;
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    let v: Value = r.json().await?;
    assert!(
        v["error"]
            .as_str()
            .unwrap()
            .starts_with("the bearer token is not valid ASCII"),
        "{v}"
    );
    farm.stop().await
}

#[tokio::test]
async fn a_noise_target_beyond_the_spp_limit_is_refused_with_the_estimate() -> Result<()> {
    // Item 9: `{"noise":1e-300}` silently extended a 32² job to the spp
    // limit (1,048,576 spp).
    let farm = InProcessCoordinator::start(|c| c.local_workers = 1).await?;
    let api = farm.api();
    let id = api.submit_render(&Render::small()).await?;
    let before = api.wait_done(&id).await?;
    let r = api
        .client()
        .post(api.url(&format!("/api/v1/jobs/{id}/extend")))
        .json(&json!({ "noise": 1e-300 }))
        .send()
        .await?;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let v: Value = r.json().await?;
    let error = v["error"].as_str().unwrap();
    assert!(
        error.contains("would take an estimated") && error.contains("at least"),
        "{error}"
    );
    // The job is untouched.
    let after = api.job(&id).await?;
    assert_eq!(
        (after["spp"].clone(), after["state"].clone()),
        (before["spp"].clone(), json!("done"))
    );
    // The suggested target is accepted.
    let suggested: f64 = error
        .split("at least ")
        .nth(1)
        .and_then(|t| t.split(',').next())
        .context("a suggested target")?
        .parse()?;
    let extended = api.extend(&id, &json!({ "noise": suggested })).await?;
    assert!(extended["spp"].as_u64().unwrap() <= 1 << 20);
    farm.stop().await
}

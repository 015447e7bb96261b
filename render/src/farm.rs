//! `render --farm URL`: the same render, done by a farm through its REST API.
//! Uploads the scene when it is a file, submits (or extends) the job,
//! follows its server-sent events on a progress bar, downloads the images.
//! Speaks only HTTP/JSON: the client knows the API, not the coordinator's code.

use std::path::PathBuf;

use futures_util::StreamExt;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{Value, json};

/// What to ask the farm for.
pub struct FarmRequest {
    /// Coordinator base URL, e.g. `http://127.0.0.1:8080`.
    pub url: String,
    /// `None`: submit a new job from `job`; `Some`: extend this job.
    pub extend: Option<(String, u32)>,
    /// The job body (scene resolved to a built-in name or an uploaded hash later).
    pub job: Value,
    /// Scene file bytes to upload first, when the scene is not built in.
    pub scene_file: Option<Vec<u8>>,
    /// The scene file's name, so the coordinator's errors name it.
    pub scene_name: Option<String>,
    pub out: Option<PathBuf>,
    pub png: Option<PathBuf>,
    pub show_progress: bool,
    /// Bearer token of the tenant, for a farm with authentication.
    pub token: Option<String>,
}

/// An error reported by the farm or the network, in words a user can act on.
#[derive(Debug)]
pub struct FarmError(pub String);

fn api(url: &str, path: &str) -> String {
    format!("{}/api/v1{path}", url.trim_end_matches('/'))
}

async fn check(resp: reqwest::Response, what: &str) -> Result<reqwest::Response, FarmError> {
    if resp.status().is_success() {
        return Ok(resp);
    }
    let status = resp.status();
    let body = resp.text().await.unwrap_or_default();
    let message = serde_json::from_str::<Value>(&body)
        .ok()
        .and_then(|v| v.get("error").and_then(Value::as_str).map(str::to_string))
        .unwrap_or(body);
    Err(FarmError(format!("{what}: {status}: {message}")))
}

fn net(what: &str) -> impl Fn(reqwest::Error) -> FarmError + '_ {
    move |e| FarmError(format!("{what}: {e}"))
}

/// Runs the request to completion; returns the final job as JSON.
pub async fn run(req: FarmRequest) -> Result<Value, FarmError> {
    let mut headers = reqwest::header::HeaderMap::new();
    if let Some(token) = &req.token {
        let value = reqwest::header::HeaderValue::from_str(&format!("Bearer {token}"))
            .map_err(|_| FarmError("the token contains characters a header cannot carry".into()))?;
        headers.insert(reqwest::header::AUTHORIZATION, value);
    }
    let client = reqwest::Client::builder()
        .default_headers(headers)
        .build()
        .map_err(net("cannot start the HTTP client"))?;
    let job = match &req.extend {
        Some((id, add)) => {
            let resp = client
                .post(api(&req.url, &format!("/jobs/{id}/extend")))
                .json(&json!({ "add_spp": add }))
                .send()
                .await
                .map_err(net("extending the job"))?;
            check(resp, "extending the job")
                .await?
                .json::<Value>()
                .await
                .map_err(net("reading the job"))?
        }
        None => {
            let mut body = req.job.clone();
            if let Some(bytes) = &req.scene_file {
                let mut url = reqwest::Url::parse(&api(&req.url, "/scenes"))
                    .map_err(|e| FarmError(format!("bad farm URL {}: {e}", req.url)))?;
                if let Some(name) = &req.scene_name {
                    url.query_pairs_mut().append_pair("name", name);
                }
                let resp = client
                    .post(url)
                    .body(bytes.clone())
                    .send()
                    .await
                    .map_err(net("uploading the scene"))?;
                let created: Value = check(resp, "uploading the scene")
                    .await?
                    .json()
                    .await
                    .map_err(net("reading the upload"))?;
                body["scene"] = created["hash"].clone();
            }
            let resp = client
                .post(api(&req.url, "/jobs"))
                .json(&body)
                .send()
                .await
                .map_err(net("submitting the job"))?;
            check(resp, "submitting the job")
                .await?
                .json::<Value>()
                .await
                .map_err(net("reading the job"))?
        }
    };
    let id = job["id"]
        .as_str()
        .ok_or_else(|| FarmError(format!("the farm answered without a job id: {job}")))?
        .to_string();
    eprintln!("job {id}");

    let bar = if req.show_progress {
        let bar = ProgressBar::new(1000);
        bar.set_style(
            ProgressStyle::with_template("{bar:40} {percent:>3}% {elapsed_precise} {msg}")
                .expect("valid template"),
        );
        bar
    } else {
        ProgressBar::hidden()
    };
    let final_job = follow(&client, &req.url, &id, &bar).await?;
    bar.finish_and_clear();
    if final_job["state"] != "done" {
        return Err(FarmError(format!(
            "job {id} ended {}: {}",
            final_job["state"],
            final_job["failure"].as_str().unwrap_or("no reason given")
        )));
    }
    for (path, file) in [(&req.out, "image.exr"), (&req.png, "image.png")] {
        if let Some(path) = path {
            let resp = client
                .get(api(&req.url, &format!("/jobs/{id}/{file}")))
                .send()
                .await
                .map_err(net("downloading the image"))?;
            let bytes = check(resp, "downloading the image")
                .await?
                .bytes()
                .await
                .map_err(net("downloading the image"))?;
            std::fs::write(path, &bytes)
                .map_err(|e| FarmError(format!("cannot write {}: {e}", path.display())))?;
        }
    }
    Ok(final_job)
}

/// Follows the job's event stream until it ends; returns its last state.
async fn follow(
    client: &reqwest::Client,
    url: &str,
    id: &str,
    bar: &ProgressBar,
) -> Result<Value, FarmError> {
    let resp = client
        .get(api(url, &format!("/jobs/{id}/events")))
        .send()
        .await
        .map_err(net("following the job"))?;
    let mut stream = check(resp, "following the job").await?.bytes_stream();
    let mut buffer = String::new();
    let mut last = Value::Null;
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(net("following the job"))?;
        buffer.push_str(&String::from_utf8_lossy(&chunk));
        // Server-sent events: records end with a blank line, payload in `data:` lines.
        while let Some(end) = buffer.find("\n\n") {
            let record: String = buffer.drain(..end + 2).collect();
            for line in record.lines() {
                if let Some(data) = line.strip_prefix("data:")
                    && let Ok(view) = serde_json::from_str::<Value>(data.trim())
                {
                    let progress = view["progress"].as_f64().unwrap_or(0.0);
                    bar.set_position((progress * 1000.0) as u64);
                    bar.set_message(format!(
                        "{} spp of {} · {:.2} M samples/s",
                        view["spp_reached"],
                        view["spp"],
                        view["samples_per_second"].as_f64().unwrap_or(0.0) / 1e6
                    ));
                    last = view;
                }
            }
            if matches!(
                last["state"].as_str(),
                Some("done" | "failed" | "cancelled")
            ) {
                return Ok(last);
            }
        }
    }
    // The stream ended (coordinator restarting?): ask once more.
    let resp = client
        .get(api(url, &format!("/jobs/{id}")))
        .send()
        .await
        .map_err(net("reading the job"))?;
    check(resp, "reading the job")
        .await?
        .json()
        .await
        .map_err(net("reading the job"))
}

//! Keeps `deploy/` honest without a container engine or a cluster: every
//! Kubernetes object is parsed into its typed `k8s-openapi` struct and
//! serialised back (k8s-openapi drops unknown fields, so a misspelt field
//! shows up as a difference), the compose file and KEDA's `ScaledObject`
//! into strict typed models, and every binary, flag, environment variable,
//! port, probe path and metric the manifests name is checked against the
//! real binaries: their `--help`, and a real coordinator and worker started
//! with the manifests' settings.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail, ensure};
use farm_tests::Api;
use k8s_openapi::api::apps::v1::{Deployment, StatefulSet};
use k8s_openapi::api::autoscaling::v2::{HorizontalPodAutoscaler, HorizontalPodAutoscalerBehavior};
use k8s_openapi::api::core::v1::{Container, PodSpec, Secret, Service};
use k8s_openapi::apimachinery::pkg::apis::meta::v1::ObjectMeta;
use k8s_openapi::apimachinery::pkg::util::intstr::IntOrString;
use serde::Deserialize;
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;
use tokio::io::{AsyncBufReadExt, BufReader};

fn deploy_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

/// The test twin of a binary the manifests run (same code, see
/// tests/Cargo.toml).
fn binary(name: &str) -> Result<&'static str> {
    match name {
        "coordinator" => Ok(env!("CARGO_BIN_EXE_farm-test-coordinator")),
        "worker" => Ok(env!("CARGO_BIN_EXE_farm-test-worker")),
        other => bail!("manifests run `{other}`, which is not a binary of this workspace"),
    }
}

fn help(name: &str) -> Result<String> {
    let out = std::process::Command::new(binary(name)?)
        .arg("--help")
        .output()?;
    ensure!(out.status.success(), "{name} --help failed");
    Ok(String::from_utf8(out.stdout)?)
}

/// Checks a command line and environment against the binary's `--help`.
fn check_invocation(bin: &str, args: &[String], env: &[&str], what: &str) -> Result<()> {
    let help = help(bin)?;
    let words: Vec<&str> = help
        .split(|c: char| c.is_whitespace() || matches!(c, ',' | '[' | ']'))
        .collect();
    for arg in args.iter().filter(|a| a.starts_with("--")) {
        let flag = arg.split('=').next().unwrap_or(arg);
        ensure!(words.contains(&flag), "{what}: `{bin}` has no flag {flag}");
    }
    for var in env {
        ensure!(
            reads_env(&help, var),
            "{what}: `{bin}` reads no environment variable {var}"
        );
    }
    Ok(())
}

/// First path at which `b` (the round trip) lost or changed something of `a`.
fn difference(a: &Value, b: &Value, path: &str) -> Option<String> {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for k in x.keys().chain(y.keys()) {
                let (va, vb) = (x.get(k), y.get(k));
                match (va, vb) {
                    (Some(va), Some(vb)) => {
                        if let Some(d) = difference(va, vb, &format!("{path}.{k}")) {
                            return Some(d);
                        }
                    }
                    (Some(_), None) => return Some(format!("{path}.{k} is not a known field")),
                    // The typed struct may add what the file left implicit
                    // (apiVersion and kind of embedded objects).
                    (None, _) => {}
                }
            }
            None
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x
            .iter()
            .zip(y)
            .enumerate()
            .find_map(|(i, (va, vb))| difference(va, vb, &format!("{path}[{i}]"))),
        _ if a == b => None,
        _ => Some(format!("{path}: {a} became {b}")),
    }
}

/// `doc` as a `T`, refusing anything the typed struct does not keep.
fn typed<T: DeserializeOwned + Serialize>(doc: &Value, file: &str) -> Result<T> {
    let t: T = serde_json::from_value(doc.clone()).with_context(|| format!("{file}: {doc}"))?;
    let back = serde_json::to_value(&t)?;
    if let Some(d) = difference(doc, &back, "") {
        bail!("{file}: {d}");
    }
    Ok(t)
}

/// Every object of `deploy/k8s/`, typed.
#[derive(Default)]
struct Cluster {
    secrets: Vec<Secret>,
    services: Vec<Service>,
    stateful_sets: Vec<StatefulSet>,
    deployments: Vec<Deployment>,
    autoscalers: Vec<HorizontalPodAutoscaler>,
}

fn cluster() -> Result<Cluster> {
    let mut c = Cluster::default();
    let mut files: Vec<PathBuf> = std::fs::read_dir(deploy_dir().join("k8s"))?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()?;
    files.sort();
    ensure!(!files.is_empty(), "no manifests in deploy/k8s");
    for path in files {
        let file = path.display().to_string();
        ensure!(
            path.extension().is_some_and(|e| e == "yaml"),
            "{file}: only .yaml manifests belong in deploy/k8s"
        );
        let docs: Vec<Value> = serde_saphyr::from_multiple(&std::fs::read_to_string(&path)?)
            .map_err(|e| anyhow!("{file}: {e}"))?;
        for doc in docs {
            match (doc["apiVersion"].as_str(), doc["kind"].as_str()) {
                (Some("v1"), Some("Secret")) => c.secrets.push(typed(&doc, &file)?),
                (Some("v1"), Some("Service")) => c.services.push(typed(&doc, &file)?),
                (Some("apps/v1"), Some("StatefulSet")) => c.stateful_sets.push(typed(&doc, &file)?),
                (Some("apps/v1"), Some("Deployment")) => c.deployments.push(typed(&doc, &file)?),
                (Some("autoscaling/v2"), Some("HorizontalPodAutoscaler")) => {
                    c.autoscalers.push(typed(&doc, &file)?)
                }
                (v, k) => bail!("{file}: unexpected object {v:?}/{k:?}"),
            }
        }
    }
    Ok(c)
}

/// The subset of KEDA's `ScaledObject` (`keda.sh/v1alpha1`) that
/// `deploy/keda/worker-scaledobject.yaml` uses, strict: k8s-openapi has no
/// type for a custom resource, and an unknown or misspelt field must fail.
#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields, rename_all = "camelCase")]
struct ScaledObject {
    api_version: String,
    kind: String,
    metadata: ObjectMeta,
    spec: ScaledObjectSpec,
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields, rename_all = "camelCase")]
struct ScaledObjectSpec {
    scale_target_ref: ScaleTargetRef,
    min_replica_count: i32,
    max_replica_count: i32,
    #[serde(skip_serializing_if = "Option::is_none")]
    polling_interval: Option<i32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    cooldown_period: Option<i32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    advanced: Option<ScaledObjectAdvanced>,
    triggers: Vec<ScaleTrigger>,
}

/// KEDA's default target is an `apps/v1` Deployment; only its name is given.
#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields, rename_all = "camelCase")]
struct ScaleTargetRef {
    name: String,
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields, rename_all = "camelCase")]
struct ScaledObjectAdvanced {
    horizontal_pod_autoscaler_config: HpaConfig,
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct HpaConfig {
    behavior: HorizontalPodAutoscalerBehavior,
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct ScaleTrigger {
    #[serde(rename = "type")]
    kind: String,
    metadata: PrometheusTrigger,
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields, rename_all = "camelCase")]
struct PrometheusTrigger {
    server_address: String,
    query: String,
    threshold: String,
}

fn scaled_object() -> Result<ScaledObject> {
    let path = deploy_dir().join("keda/worker-scaledobject.yaml");
    let file = path.display().to_string();
    let doc: Value = serde_saphyr::from_str(&std::fs::read_to_string(&path)?)
        .map_err(|e| anyhow!("{file}: {e}"))?;
    typed(&doc, &file)
}

/// The external metrics an HPA scales on, by name.
fn external_metrics(hpa: &HorizontalPodAutoscaler) -> Vec<&str> {
    hpa.spec
        .metrics
        .iter()
        .flatten()
        .filter_map(|m| m.external.as_ref())
        .map(|e| e.metric.name.as_str())
        .collect()
}

/// The metric names (`farm_…`) a PromQL query reads.
fn metrics_in(query: &str) -> Vec<&str> {
    query
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .filter(|w| w.starts_with("farm_"))
        .collect()
}

fn pod_spec<'a>(template: Option<&'a PodSpec>, what: &str) -> Result<&'a PodSpec> {
    template.with_context(|| format!("{what} has no pod spec"))
}

fn only_container<'a>(pod: &'a PodSpec, what: &str) -> Result<&'a Container> {
    ensure!(pod.containers.len() == 1, "{what}: one container expected");
    Ok(&pod.containers[0])
}

fn env_names(c: &Container) -> Vec<&str> {
    c.env.iter().flatten().map(|e| e.name.as_str()).collect()
}

fn env_value<'a>(c: &'a Container, name: &str) -> Option<&'a str> {
    c.env
        .iter()
        .flatten()
        .find(|e| e.name == name)?
        .value
        .as_deref()
}

fn port_of(addr: &str) -> Result<i32> {
    Ok(addr
        .rsplit(':')
        .next()
        .context("no port")?
        .trim_end_matches('/')
        .parse()?)
}

fn container_port(c: &Container, name: &str) -> Result<i32> {
    c.ports
        .iter()
        .flatten()
        .find(|p| p.name.as_deref() == Some(name))
        .map(|p| p.container_port)
        .with_context(|| format!("container {} has no port named {name}", c.name))
}

/// An environment value as a container would see it: secrets resolved from
/// the manifests' Secret, pod fields given test values.
fn resolve_env(c: &Container, secrets: &[Secret], pod_name: &str) -> Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    for e in c.env.iter().flatten() {
        let value = if let Some(v) = &e.value {
            v.clone()
        } else {
            let from = e.value_from.as_ref().context("env without a value")?;
            if let Some(r) = &from.secret_key_ref {
                let secret = secrets
                    .iter()
                    .find(|s| s.metadata.name.as_deref() == Some(r.name.as_str()))
                    .with_context(|| format!("{}: no Secret named {}", e.name, r.name))?;
                secret
                    .string_data
                    .as_ref()
                    .and_then(|d| d.get(&r.key))
                    .cloned()
                    .with_context(|| {
                        format!("{}: Secret {} has no key {}", e.name, r.name, r.key)
                    })?
            } else if from.field_ref.is_some() {
                pod_name.to_string()
            } else {
                bail!("{}: unsupported valueFrom", e.name);
            }
        };
        out.push((e.name.clone(), value));
    }
    Ok(out)
}

/// A binary started like the manifest starts it; killed on drop.
struct Started {
    child: tokio::process::Child,
    /// Its stdout lines (the coordinator prints its addresses).
    lines: tokio::io::Lines<BufReader<tokio::process::ChildStdout>>,
}

fn start(bin: &str, args: &[String], env: &[(String, String)]) -> Result<Started> {
    let mut child = tokio::process::Command::new(binary(bin)?)
        .args(args)
        .env_clear()
        .envs(env.iter().map(|(k, v)| (k, v)))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true)
        .spawn()?;
    let lines = BufReader::new(child.stdout.take().context("stdout")?).lines();
    Ok(Started { child, lines })
}

#[test]
fn every_kubernetes_object_parses_into_its_type_without_unknown_fields() -> Result<()> {
    let c = cluster()?;
    ensure!(c.secrets.len() == 1, "one Secret for the tokens");
    ensure!(c.stateful_sets.len() == 1, "the coordinator's StatefulSet");
    ensure!(c.deployments.len() == 1, "the workers' Deployment");
    ensure!(c.autoscalers.len() == 1, "the workers' autoscaler");
    ensure!(!c.services.is_empty());
    Ok(())
}

#[test]
fn a_misspelt_field_is_caught_by_the_round_trip() {
    let doc: Value = serde_json::json!({
        "apiVersion": "v1", "kind": "Service",
        "metadata": {"name": "x"},
        "spec": {"selectr": {"a": "b"}}
    });
    let err = typed::<Service>(&doc, "inline").unwrap_err().to_string();
    assert!(err.contains(".spec.selectr is not a known field"), "{err}");
}

#[test]
fn kubernetes_wiring_is_consistent() -> Result<()> {
    let c = cluster()?;
    let sts = &c.stateful_sets[0];
    let sts_spec = &sts.spec;
    ensure!(
        sts_spec.replicas == Some(1),
        "the coordinator is one process"
    );
    let coord_pod = pod_spec(sts_spec.template.spec.as_ref(), "StatefulSet")?;
    let coord = only_container(coord_pod, "coordinator")?;
    let worker_dep = &c.deployments[0];
    let worker_spec = &worker_dep.spec;
    let worker_pod = pod_spec(worker_spec.template.spec.as_ref(), "Deployment")?;
    let worker = only_container(worker_pod, "worker")?;

    // Commands, flags and environment variables exist in the binaries.
    for (ct, what) in [(coord, "coordinator"), (worker, "worker")] {
        let command = ct.command.as_ref().context("explicit command")?;
        ensure!(command.len() == 1, "{what}: command is the binary alone");
        check_invocation(
            &command[0],
            ct.args.as_deref().unwrap_or_default(),
            &env_names(ct),
            what,
        )?;
        ensure!(
            ct.image.as_deref() == Some(IMAGE),
            "{what}: image {:?} is not {IMAGE}",
            ct.image
        );
        let sc = ct.security_context.as_ref().context("securityContext")?;
        ensure!(sc.allow_privilege_escalation == Some(false));
    }
    for pod in [coord_pod, worker_pod] {
        let sc = pod
            .security_context
            .as_ref()
            .context("pod securityContext")?;
        ensure!(sc.run_as_non_root == Some(true));
        ensure!(sc.run_as_user == Some(RUNTIME_UID), "the image's uid");
    }

    // Container ports are the ones the coordinator listens on.
    let http_port = container_port(coord, "http")?;
    let grpc_port = container_port(coord, "grpc")?;
    ensure!(port_of(env_value(coord, "FARM_HTTP").context("FARM_HTTP")?)? == http_port);
    ensure!(port_of(env_value(coord, "FARM_GRPC").context("FARM_GRPC")?)? == grpc_port);

    // Probes ask the http port (paths are checked on a real server below).
    for probe in [&coord.liveness_probe, &coord.readiness_probe] {
        let get = probe
            .as_ref()
            .and_then(|p| p.http_get.as_ref())
            .context("coordinator probes are HTTP GETs")?;
        ensure!(get.port == IntOrString::String("http".into()));
    }

    // The store's volume is mounted where FARM_DATA_DIR points.
    let claim = sts_spec
        .volume_claim_templates
        .as_ref()
        .and_then(|v| v.first())
        .context("a volume claim template for the store")?;
    let claim_name = claim.metadata.name.as_deref().context("claim name")?;
    let data_mount = coord
        .volume_mounts
        .iter()
        .flatten()
        .find(|m| m.name == claim_name)
        .context("the store's volume is mounted")?;
    ensure!(Some(data_mount.mount_path.as_str()) == env_value(coord, "FARM_DATA_DIR"));

    // Services select the pods and target named container ports; workers
    // reach the coordinator's Service on its grpc port.
    let labels = sts_spec
        .template
        .metadata
        .as_ref()
        .and_then(|m| m.labels.clone())
        .unwrap_or_default();
    for svc in &c.services {
        let spec = svc.spec.as_ref().context("Service spec")?;
        let selector = spec.selector.as_ref().context("Service selector")?;
        ensure!(selector.iter().all(|(k, v)| labels.get(k) == Some(v)));
        for p in spec.ports.iter().flatten() {
            match &p.target_port {
                Some(IntOrString::String(name)) => {
                    container_port(coord, name)?;
                }
                other => bail!(
                    "Service port {:?} targets {other:?}, not a named port",
                    p.name
                ),
            }
        }
    }
    ensure!(
        c.services.iter().any(|s| s.metadata.name.as_deref()
            == Some(sts_spec.service_name.as_deref().unwrap_or_default())),
        "the StatefulSet's serviceName exists"
    );
    let target = env_value(worker, "FARM_COORDINATOR").context("FARM_COORDINATOR")?;
    let (host, port) = target
        .trim_start_matches("http://")
        .split_once(':')
        .context("host:port")?;
    let svc = c
        .services
        .iter()
        .find(|s| s.metadata.name.as_deref() == Some(host))
        .with_context(|| format!("workers dial {host}, which is no Service"))?;
    let grpc = svc
        .spec
        .as_ref()
        .and_then(|s| s.ports.as_ref())
        .and_then(|ps| ps.iter().find(|p| p.name.as_deref() == Some("grpc")))
        .context("the Service has a grpc port")?;
    ensure!(grpc.port.to_string() == port);

    // Workers reserve what they use.
    let requests = worker
        .resources
        .as_ref()
        .and_then(|r| r.requests.as_ref())
        .context("worker resource requests")?;
    ensure!(requests.contains_key("cpu") && requests.contains_key("memory"));

    // The autoscaler scales that Deployment.
    let hpa = &c.autoscalers[0].spec;
    ensure!(hpa.scale_target_ref.kind == "Deployment");
    ensure!(Some(hpa.scale_target_ref.name.as_str()) == worker_dep.metadata.name.as_deref());
    ensure!(hpa.min_replicas.unwrap_or(1) >= 1 && hpa.max_replicas > 1);
    // On the queue, and on the leases too: the queue alone, once it has run
    // dry, would scale away workers still rendering.
    let external = external_metrics(&c.autoscalers[0]);
    ensure!(
        external.contains(&"farm_queue_depth") && external.contains(&"farm_tasks_leased"),
        "the HPA scales on the queue and the leases, not only {external:?}"
    );
    Ok(())
}

#[test]
fn the_keda_scaled_object_scales_the_worker_deployment_to_zero_when_idle() -> Result<()> {
    let c = cluster()?;
    let so = scaled_object()?;
    ensure!(so.api_version == "keda.sh/v1alpha1" && so.kind == "ScaledObject");
    let worker = c.deployments[0].metadata.name.as_deref();
    ensure!(
        Some(so.spec.scale_target_ref.name.as_str()) == worker,
        "the ScaledObject scales {}, not the workers' Deployment",
        so.spec.scale_target_ref.name
    );
    // It replaces the HPA on the same Deployment, so the two must agree on
    // the ceiling and on scaling down slowly.
    let hpa = &c.autoscalers[0].spec;
    ensure!(so.spec.min_replica_count == 0 && so.spec.max_replica_count == hpa.max_replicas);
    let slow = |b: Option<&HorizontalPodAutoscalerBehavior>| {
        b.and_then(|b| b.scale_down.as_ref())
            .and_then(|d| d.stabilization_window_seconds)
    };
    let behavior = so
        .spec
        .advanced
        .as_ref()
        .map(|a| &a.horizontal_pod_autoscaler_config.behavior);
    ensure!(slow(behavior).is_some() && slow(behavior) == slow(hpa.behavior.as_ref()));
    let [trigger] = so.spec.triggers.as_slice() else {
        bail!("one trigger");
    };
    ensure!(trigger.kind == "prometheus");
    let threshold: f64 = trigger.metadata.threshold.parse()?;
    ensure!(threshold > 0.0);
    // The workers holding leases count as well as the queue, so that a
    // draining queue cannot scale busy workers away.
    let metrics = metrics_in(&trigger.metadata.query);
    ensure!(
        metrics.contains(&"farm_tasks_leased") && metrics.contains(&"farm_queue_depth"),
        "the query reads leases and the queue: {}",
        trigger.metadata.query
    );
    Ok(())
}

/// The image every manifest runs, as `deploy/README.md` builds it.
const IMAGE: &str = "render-farm:0.1.0";
/// The uid the Dockerfile's runtime stage runs as.
const RUNTIME_UID: i64 = 10001;

#[test]
fn the_dockerfile_builds_the_binaries_the_manifests_run_as_non_root() -> Result<()> {
    let text = std::fs::read_to_string(deploy_dir().join("Dockerfile"))?;
    let stages = text.matches("\nFROM ").count() + usize::from(text.starts_with("FROM "));
    ensure!(stages >= 2, "a multi-stage build");
    let runtime = text.rsplit("\nFROM ").next().unwrap_or_default();
    for bin in ["coordinator", "worker", "render"] {
        ensure!(text.contains(&format!("--bin {bin}")), "builds {bin}");
        ensure!(
            text.contains(&format!("target/release/{bin}")),
            "copies {bin}"
        );
    }
    let user = runtime
        .lines()
        .find_map(|l| l.strip_prefix("USER "))
        .context("the runtime stage sets USER")?;
    ensure!(user.split(':').next() == Some(&RUNTIME_UID.to_string()[..]));
    // Every ENV it sets is an option of the coordinator.
    let help = help("coordinator")?;
    for var in runtime
        .split(|c: char| c.is_whitespace())
        .filter_map(|w| w.split_once('=').map(|(k, _)| k))
        .filter(|k| k.starts_with("FARM_"))
    {
        ensure!(reads_env(&help, var), "Dockerfile sets unknown {var}");
    }
    Ok(())
}

/// The subset of the Compose specification `deploy/compose.yaml` uses,
/// strict: a field this model does not know is an error rather than
/// silently ignored.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Compose {
    name: String,
    services: BTreeMap<String, ComposeService>,
    #[serde(default)]
    volumes: BTreeMap<String, Value>,
    #[serde(default)]
    secrets: BTreeMap<String, ComposeSecret>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ComposeService {
    image: String,
    build: Option<ComposeBuild>,
    command: Vec<String>,
    #[serde(default)]
    environment: BTreeMap<String, String>,
    #[serde(default)]
    ports: Vec<String>,
    #[serde(default)]
    volumes: Vec<String>,
    #[serde(default)]
    secrets: Vec<String>,
    restart: Option<String>,
    healthcheck: Option<ComposeHealthcheck>,
    #[serde(default)]
    depends_on: BTreeMap<String, ComposeDependency>,
    container_name: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ComposeBuild {
    context: String,
    dockerfile: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ComposeHealthcheck {
    test: Vec<String>,
    interval: String,
    timeout: String,
    retries: u32,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ComposeDependency {
    condition: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ComposeSecret {
    file: String,
}

#[test]
fn compose_runs_a_coordinator_with_a_volume_and_a_scalable_worker() -> Result<()> {
    let path = deploy_dir().join("compose.yaml");
    let compose: Compose = serde_saphyr::from_str(&std::fs::read_to_string(&path)?)
        .map_err(|e| anyhow!("compose.yaml: {e}"))?;
    ensure!(!compose.name.is_empty());
    let coord = compose
        .services
        .get("coordinator")
        .context("a coordinator")?;
    let worker = compose.services.get("worker").context("a worker service")?;
    for (name, s) in &compose.services {
        ensure!(s.image == IMAGE, "{name}: image {}", s.image);
        ensure!(s.command.len() == 1, "{name}: command is the binary alone");
        let vars: Vec<&str> = s.environment.keys().map(String::as_str).collect();
        check_invocation(&s.command[0], &s.command[1..], &vars, name)?;
        for dep in s.depends_on.keys() {
            ensure!(
                compose.services.contains_key(dep),
                "{name} depends on {dep}"
            );
        }
        for secret in &s.secrets {
            ensure!(
                compose.secrets.contains_key(secret),
                "{name}: secret {secret}"
            );
        }
        if let Some(r) = &s.restart {
            ensure!(["no", "always", "on-failure", "unless-stopped"].contains(&r.as_str()));
        }
    }
    let build = coord
        .build
        .as_ref()
        .context("the coordinator builds the image")?;
    ensure!(
        path.parent()
            .unwrap()
            .join(&build.context)
            .join(&build.dockerfile)
            .is_file(),
        "the Dockerfile is where compose looks"
    );
    // `--scale worker=N` needs no fixed name and no host port.
    ensure!(worker.container_name.is_none() && worker.ports.is_empty());
    // The coordinator publishes its REST port and keeps its store on a volume.
    let http = port_of(&coord.environment["FARM_HTTP"])?;
    ensure!(coord.ports.iter().any(|p| p.ends_with(&format!(":{http}"))));
    let data = &coord.environment["FARM_DATA_DIR"];
    let volume = coord
        .volumes
        .iter()
        .find_map(|v| v.strip_suffix(&format!(":{data}")))
        .context("a volume at FARM_DATA_DIR")?;
    ensure!(
        compose.volumes.contains_key(volume),
        "named volume {volume}"
    );
    let tokens = &coord.environment["FARM_TOKENS_FILE"];
    let secret = tokens
        .strip_prefix("/run/secrets/")
        .context("the tokens file is a compose secret")?;
    ensure!(coord.secrets.iter().any(|s| s == secret));
    // Workers dial the coordinator service on its gRPC port.
    let target = worker.environment["FARM_COORDINATOR"].trim_start_matches("http://");
    let (host, port) = target.split_once(':').context("host:port")?;
    ensure!(compose.services.contains_key(host));
    ensure!(port.parse::<i32>()? == port_of(&compose.services[host].environment["FARM_GRPC"])?);
    // The health check asks /readyz on the REST port, and workers wait for it.
    let health = coord.healthcheck.as_ref().context("a health check")?;
    let check = health.test.join(" ");
    ensure!(check.contains("/readyz") && check.contains(&format!("/{http} ")));
    ensure!(health.retries >= 1);
    for d in [&health.interval, &health.timeout] {
        ensure!(
            d.ends_with('s') && d[..d.len() - 1].parse::<u32>().is_ok(),
            "duration {d}"
        );
    }
    ensure!(worker.depends_on["coordinator"].condition == "service_healthy");
    // Secrets come from files beside compose.yaml, never from the image.
    for s in compose.secrets.values() {
        ensure!(Path::new(&s.file).is_relative(), "secret file {}", s.file);
    }
    Ok(())
}

#[tokio::test]
async fn the_manifests_settings_start_a_real_farm_that_answers_the_probes() -> Result<()> {
    let c = cluster()?;
    let sts_spec = &c.stateful_sets[0].spec;
    let coord_pod = pod_spec(sts_spec.template.spec.as_ref(), "StatefulSet")?;
    let coord = only_container(coord_pod, "coordinator")?;
    let worker_spec = &c.deployments[0].spec;
    let worker = only_container(
        pod_spec(worker_spec.template.spec.as_ref(), "Deployment")?,
        "worker",
    )?;
    let dir = tempfile::tempdir()?;

    // The coordinator's environment as the pod sees it, with the volumes'
    // paths moved into a temporary directory and loopback ports.
    let mut env = resolve_env(coord, &c.secrets, "farm-coordinator-0")?;
    let mut mounts = BTreeMap::new();
    for m in coord.volume_mounts.iter().flatten() {
        let local = dir.path().join(&m.name);
        let volume = coord_pod
            .volumes
            .iter()
            .flatten()
            .find(|v| v.name == m.name);
        if let Some(secret) = volume.and_then(|v| v.secret.as_ref()) {
            let s = c
                .secrets
                .iter()
                .find(|s| s.metadata.name == secret.secret_name)
                .context("mounted Secret exists")?;
            let key = m
                .sub_path
                .as_deref()
                .context("secrets are mounted as files")?;
            let item = secret
                .items
                .iter()
                .flatten()
                .find(|i| i.path == key)
                .context("subPath is an item of the Secret")?;
            let data = s
                .string_data
                .as_ref()
                .and_then(|d| d.get(&item.key))
                .context("the Secret has that key")?;
            std::fs::write(&local, data)?;
        } else {
            std::fs::create_dir_all(&local)?;
        }
        mounts.insert(m.mount_path.clone(), local);
    }
    for (k, v) in env.iter_mut() {
        if let Some(local) = mounts.get(v.as_str()) {
            *v = local.display().to_string();
        } else if k == "FARM_HTTP" || k == "FARM_GRPC" {
            *v = "127.0.0.1:0".into();
        }
    }
    let args = coord.args.clone().unwrap_or_default();
    let mut coordinator = start(&coord.command.as_ref().unwrap()[0], &args, &env)?;
    let line = tokio::time::timeout(Duration::from_secs(60), coordinator.lines.next_line())
        .await??
        .context("the coordinator exited: its manifest settings are refused")?;
    let addr = |name: &str| -> Result<String> {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(name))
            .map(|a| format!("http://{a}"))
            .with_context(|| format!("unexpected line {line:?}"))
    };
    let (http, grpc) = (addr("http=")?, addr("grpc=")?);
    let anonymous = Api::new(&http);
    anonymous.wait_healthy().await?;

    // Probe paths answer 200 without a token.
    for probe in [
        &coord.liveness_probe,
        &coord.readiness_probe,
        &coord.startup_probe,
    ] {
        let Some(path) = probe
            .as_ref()
            .and_then(|p| p.http_get.as_ref())
            .and_then(|g| g.path.clone())
        else {
            continue;
        };
        let status = anonymous
            .client()
            .get(anonymous.url(&path))
            .send()
            .await?
            .status();
        ensure!(status == 200, "probe {path} answered {status}");
    }
    // The tokens file from the Secret is what guards the API.
    let secret_tokens = c.secrets[0]
        .string_data
        .as_ref()
        .and_then(|d| d.get("tokens"))
        .context("tokens")?;
    let token = secret_tokens
        .lines()
        .find_map(|l| l.split_once(':').map(|(_, t)| t.trim().to_string()))
        .context("a tenant token")?;
    let tenant = Api::with_token(&http, &token);
    let status = anonymous
        .client()
        .get(anonymous.url("/api/v1/jobs"))
        .send()
        .await?
        .status();
    ensure!(status == 401, "the API is open: {status}");

    // A worker started as the Deployment starts it joins this coordinator.
    let mut worker_env = resolve_env(worker, &c.secrets, "farm-worker-test")?;
    for (k, v) in worker_env.iter_mut() {
        if k == "FARM_COORDINATOR" {
            *v = grpc.clone();
        }
    }
    let worker_args = worker.args.clone().unwrap_or_default();
    let _worker = start(
        &worker.command.as_ref().unwrap()[0],
        &worker_args,
        &worker_env,
    )?;
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let workers = tenant.workers().await?;
        if workers
            .as_array()
            .is_some_and(|w| w.iter().any(|w| w["name"] == "farm-worker-test"))
        {
            break;
        }
        ensure!(Instant::now() < deadline, "the worker did not register");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    // The autoscalers' metrics (the HPA's and the ScaledObject's) are ones
    // the coordinator serves.
    let metrics = anonymous.metrics_text().await?;
    let keda = scaled_object()?;
    let queries = keda.spec.triggers.iter().map(|t| t.metadata.query.as_str());
    for name in external_metrics(&c.autoscalers[0])
        .into_iter()
        .chain(queries.flat_map(metrics_in))
    {
        ensure!(
            metrics.lines().any(|l| l.starts_with(&format!("{name} "))),
            "/metrics has no {name}"
        );
    }
    coordinator.child.kill().await?;
    Ok(())
}

/// Whether clap's `--help` lists `var` exactly (`[env: VAR=…]`, or
/// `[env: VAR]` for hidden values), not merely a longer name starting so.
fn reads_env(help: &str, var: &str) -> bool {
    help.contains(&format!("[env: {var}=")) || help.contains(&format!("[env: {var}]"))
}

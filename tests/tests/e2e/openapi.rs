//! The served OpenAPI document (issue 31, item 8), parsed with a maintained
//! OpenAPI 3.1 crate (`oas3`) from a real coordinator: every response
//! described, the bearer scheme on exactly the operations that ask for a
//! token (checked by calling each one without), every status each
//! operation can answer (the coordinator's table of them) documented, and
//! the request bodies typed as the server reads them.

use std::collections::BTreeSet;

use anyhow::{Context, Result, bail, ensure};
use farm_coordinator::TenantTokens;
use farm_coordinator::http::{ROUTES, statuses_of};
use farm_tests::InProcessCoordinator;
use oas3::spec::{ObjectOrReference, ObjectSchema, Operation, Schema, SecurityScheme};

const TOKEN: &str = "openapi-token-0123456789";

async fn served() -> Result<(InProcessCoordinator, oas3::Spec)> {
    let farm = InProcessCoordinator::start(|c| {
        c.access.tenants = TenantTokens::parse(&format!("alice:{TOKEN}")).unwrap();
    })
    .await?;
    let api = farm.api();
    let text = api
        .client()
        .get(api.url("/api/v1/openapi.json"))
        .send()
        .await?
        .error_for_status()?
        .text()
        .await?;
    let spec = oas3::from_json(&text).context("the document does not parse as OpenAPI 3.1")?;
    Ok((farm, spec))
}

fn operations(spec: &oas3::Spec) -> Vec<(String, &'static str, &Operation)> {
    let mut all = Vec::new();
    for (path, item) in spec.paths.iter().flatten() {
        for (method, op) in [
            ("get", &item.get),
            ("post", &item.post),
            ("put", &item.put),
            ("delete", &item.delete),
            ("patch", &item.patch),
        ] {
            if let Some(op) = op {
                all.push((path.clone(), method, op));
            }
        }
    }
    all
}

/// `schema` with its references followed, as an object schema.
fn object(spec: &oas3::Spec, schema: &Schema) -> Result<ObjectSchema> {
    match schema.resolve(spec)? {
        Schema::Object(o) => match *o {
            ObjectOrReference::Object(o) => Ok(o),
            ObjectOrReference::Ref { ref_path, .. } => bail!("unresolved {ref_path}"),
        },
        Schema::Boolean(_) => bail!("a boolean schema"),
    }
}

fn component(spec: &oas3::Spec, name: &str) -> Result<ObjectSchema> {
    let schema = spec
        .components
        .as_ref()
        .and_then(|c| c.schemas.get(name))
        .with_context(|| format!("no schema {name}"))?;
    object(spec, schema)
}

#[tokio::test]
async fn every_operation_documents_every_status_it_can_answer_with_a_description() -> Result<()> {
    let (farm, spec) = served().await?;
    let ops = operations(&spec);
    let documented: BTreeSet<(String, String)> = ops
        .iter()
        .map(|(p, m, _)| (m.to_string(), p.clone()))
        .collect();
    let listed: BTreeSet<(String, String)> = ROUTES
        .iter()
        .map(|r| (r.method.to_string(), r.path.to_string()))
        .collect();
    assert_eq!(
        documented, listed,
        "the document and the route table differ"
    );
    for (path, method, op) in &ops {
        let responses = op.responses.as_ref().context("no responses")?;
        let codes: BTreeSet<u16> = responses.keys().map(|k| k.parse().unwrap()).collect();
        let wanted: BTreeSet<u16> = statuses_of(method, path).unwrap().into_iter().collect();
        let missing: Vec<_> = wanted.difference(&codes).collect();
        ensure!(
            missing.is_empty(),
            "{method} {path} does not document {missing:?}"
        );
        for (code, response) in op.responses(&spec) {
            ensure!(
                response
                    .description
                    .as_deref()
                    .is_some_and(|d| !d.is_empty()),
                "{method} {path} {code} has no description"
            );
            if code.starts_with('4') || code.starts_with('5') {
                ensure!(
                    response.content.contains_key("application/json"),
                    "{method} {path} {code} is not documented as JSON"
                );
            }
        }
    }
    farm.stop().await
}

#[tokio::test]
async fn the_bearer_scheme_covers_exactly_the_operations_that_ask_for_a_token() -> Result<()> {
    let (farm, spec) = served().await?;
    let schemes = &spec
        .components
        .as_ref()
        .context("components")?
        .security_schemes;
    let bearer = schemes
        .get("bearer")
        .context("no `bearer` security scheme")?
        .resolve(&spec)?;
    assert!(
        matches!(&bearer, SecurityScheme::Http { scheme, .. } if scheme.eq_ignore_ascii_case("bearer")),
        "{bearer:?}"
    );
    let api = farm.api();
    for (path, method, op) in operations(&spec) {
        let secured = op.security.iter().any(|r| r.0.contains_key("bearer"));
        // Calling it without a token says whether it really needs one.
        let url = api.url(&path.replace("{id}", "1").replace("{hash}", "0"));
        let request = match method {
            "get" => api.client().get(url),
            "post" => api.client().post(url),
            "delete" => api.client().delete(url),
            other => bail!("unexpected method {other}"),
        };
        let status = request.send().await?.status();
        assert_eq!(
            status == 401,
            secured,
            "{method} {path}: {status} without a token, documented secured={secured}"
        );
    }
    farm.stop().await
}

#[tokio::test]
async fn request_bodies_are_typed_as_the_server_reads_them() -> Result<()> {
    let (farm, spec) = served().await?;
    let ops = operations(&spec);
    let op = |method: &str, path: &str| {
        ops.iter()
            .find(|(p, m, _)| *m == method && p == path)
            .map(|(_, _, o)| *o)
            .with_context(|| format!("no {method} {path}"))
    };

    // The scene upload is raw bytes.
    let upload = op("post", "/api/v1/scenes")?
        .request_body(&spec)?
        .context("no upload body")?;
    let media = upload
        .content
        .get("application/octet-stream")
        .context("the upload is not application/octet-stream")?;
    let schema = object(&spec, media.schema.as_ref().context("no schema")?)?;
    assert_eq!(
        serde_json::to_value(&schema.schema_type)?,
        "string",
        "{schema:?}"
    );
    assert_eq!(schema.format.as_deref(), Some("binary"));

    // Counts start at 1 where the server requires it; seeds fit a double.
    let job = component(&spec, "CreateJobRequest")?;
    for (field, min) in [
        ("width", 1),
        ("height", 1),
        ("spp", 1),
        ("max_depth", 1),
        ("rr_depth", 1),
        ("pass_spp", 1),
        ("tile_size", 8),
    ] {
        let property = object(&spec, job.properties.get(field).context(field)?)?;
        assert_eq!(
            property.minimum.as_ref().and_then(|m| m.as_u64()),
            Some(min),
            "{field}"
        );
    }
    let seed = object(&spec, job.properties.get("seed").context("seed")?)?;
    assert_eq!(
        seed.maximum.as_ref().and_then(|m| m.as_u64()),
        Some((1 << 53) - 1)
    );

    // The extend body is one of three, each with its one field.
    let extend = op("post", "/api/v1/jobs/{id}/extend")?
        .request_body(&spec)?
        .context("no extend body")?;
    let schema = object(
        &spec,
        extend.content["application/json"]
            .schema
            .as_ref()
            .context("no schema")?,
    )?;
    let alternatives: Vec<Vec<String>> = schema
        .one_of
        .iter()
        .map(|s| object(&spec, s).map(|o| o.required))
        .collect::<Result<_>>()?;
    assert_eq!(
        alternatives,
        vec![
            vec!["spp".to_string()],
            vec!["add_spp".to_string()],
            vec!["noise".to_string()]
        ]
    );
    farm.stop().await
}

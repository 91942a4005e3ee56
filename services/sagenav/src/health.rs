//! `sagenav health`: the probe container healthchecks run. A gRPC address is asked
//! through the standard health protocol (`grpc.health.v1.Health/Check`), an `http://`
//! URL by GET; the exit status is 0 only when the answer is SERVING (or a 2xx).

use std::time::Duration;

use anyhow::{bail, Context};
use clap::Args;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

#[derive(Args)]
pub struct HealthArgs {
    /// `host:port` or `grpc://host:port` (gRPC health), or an `http://` URL (GET).
    #[arg(long, default_value = "127.0.0.1:50051", env = "SAGENAV__HEALTH__ADDR")]
    pub addr: String,
    /// gRPC: the service to ask about; empty asks about the server as a whole.
    #[arg(long, default_value = "")]
    pub service: String,
    /// Give up after this many milliseconds.
    #[arg(long, default_value_t = 2_000)]
    pub timeout_ms: u64,
}

pub fn health(a: HealthArgs) -> anyhow::Result<()> {
    let timeout = Duration::from_millis(a.timeout_ms);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let verdict = rt.block_on(async {
        tokio::time::timeout(timeout, async {
            if a.addr.starts_with("http://") || a.addr.starts_with("https://") {
                http(&a.addr).await
            } else {
                grpc(&a.addr, &a.service).await
            }
        })
        .await
        .with_context(|| format!("{}: no answer within {} ms", a.addr, a.timeout_ms))?
    })?;
    println!("{verdict}");
    Ok(())
}

async fn grpc(addr: &str, service: &str) -> anyhow::Result<String> {
    let uri = format!("http://{}", addr.trim_start_matches("grpc://").trim_start_matches("http://"));
    let channel = tonic::transport::Endpoint::from_shared(uri.clone()).with_context(|| format!("--addr {addr:?}"))?.connect().await.with_context(|| format!("connecting to {addr}"))?;
    let reply = HealthClient::new(channel).check(HealthCheckRequest { service: service.to_string() }).await.with_context(|| format!("{addr}: health check"))?.into_inner();
    let status = ServingStatus::try_from(reply.status).unwrap_or(ServingStatus::Unknown);
    let what = if service.is_empty() { "server" } else { service };
    if status != ServingStatus::Serving {
        bail!("{addr}: {what} is {}", status.as_str_name());
    }
    Ok(format!("{addr}: {what} is SERVING"))
}

async fn http(url: &str) -> anyhow::Result<String> {
    let r = reqwest::get(url).await.with_context(|| format!("GET {url}"))?;
    let status = r.status();
    let body = r.text().await.unwrap_or_default();
    if !status.is_success() {
        bail!("GET {url}: {status}: {}", body.trim());
    }
    Ok(format!("GET {url}: {status} {}", body.trim()))
}

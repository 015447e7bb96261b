//! A TCP proxy between the workers and the coordinator's gRPC port that cuts
//! connections after a planned number of bytes in either direction: mid
//! HTTP/2 frame, mid lease, mid result, mid acknowledgement.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::Result;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::task::JoinHandle;

use super::schedule::CutPlan;

/// A running proxy (stopped on drop).
pub struct CuttingProxy {
    /// Where workers connect, e.g. `http://127.0.0.1:40123`.
    pub url: String,
    /// When each cut happened, for the report and the recovery time.
    cuts: Arc<Mutex<Vec<Instant>>>,
    /// The accept loop; aborting it drops the listener.
    accept: JoinHandle<()>,
    /// Live connections' pumps, aborted with the proxy so that no old
    /// connection outlives its schedule.
    conns: Arc<Mutex<Vec<JoinHandle<()>>>>,
}

impl CuttingProxy {
    /// Listens on a fresh loopback port and forwards to `target`; the n-th
    /// accepted connection is cut as `plan[n]` says, later ones never.
    pub async fn start(target: SocketAddr, plan: Vec<CutPlan>) -> Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("http://{}", listener.local_addr()?);
        let cuts = Arc::new(Mutex::new(Vec::new()));
        let conns: Arc<Mutex<Vec<JoinHandle<()>>>> = Arc::new(Mutex::new(Vec::new()));
        let accept = tokio::spawn({
            let (cuts, conns) = (cuts.clone(), conns.clone());
            async move {
                let mut n = 0;
                while let Ok((inbound, _)) = listener.accept().await {
                    let cut = plan.get(n).copied().unwrap_or(CutPlan {
                        up: None,
                        down: None,
                    });
                    n += 1;
                    let cuts = cuts.clone();
                    let pump = tokio::spawn(async move {
                        // The coordinator down: the worker sees its
                        // connection closed at once, as a refusal would.
                        let Ok(outbound) = TcpStream::connect(target).await else {
                            return;
                        };
                        let _ = inbound.set_nodelay(true);
                        let _ = outbound.set_nodelay(true);
                        if forward(inbound, outbound, cut).await {
                            cuts.lock().expect("cuts lock").push(Instant::now());
                        }
                        // Dropping both streams closes them: the cut.
                    });
                    let mut conns = conns.lock().expect("conns lock");
                    conns.retain(|c| !c.is_finished());
                    conns.push(pump);
                }
            }
        });
        Ok(Self {
            url,
            cuts,
            accept,
            conns,
        })
    }

    /// The cuts made so far.
    pub fn cuts(&self) -> Vec<Instant> {
        self.cuts.lock().expect("cuts lock").clone()
    }
}

impl Drop for CuttingProxy {
    fn drop(&mut self) {
        self.accept.abort();
        for c in self.conns.lock().expect("conns lock").drain(..) {
            c.abort();
        }
    }
}

/// Copies both ways until either side closes (false) or a direction has
/// forwarded its planned bytes (true: cut).
async fn forward(inbound: TcpStream, outbound: TcpStream, cut: CutPlan) -> bool {
    let (in_read, in_write) = inbound.into_split();
    let (out_read, out_write) = outbound.into_split();
    tokio::select! {
        cut = pump(in_read, out_write, cut.up) => cut,
        cut = pump(out_read, in_write, cut.down) => cut,
    }
}

/// Copies `from` to `to`; after `limit` bytes (when set) stops and says so.
async fn pump(
    mut from: impl AsyncRead + Unpin,
    mut to: impl AsyncWrite + Unpin,
    limit: Option<u64>,
) -> bool {
    let mut left = limit.unwrap_or(u64::MAX);
    let mut buf = vec![0u8; 16 * 1024];
    loop {
        let n = match from.read(&mut buf).await {
            Ok(0) | Err(_) => return false,
            Ok(n) => n,
        };
        let send = (n as u64).min(left) as usize;
        if to.write_all(&buf[..send]).await.is_err() {
            return false;
        }
        left -= send as u64;
        if left == 0 {
            let _ = to.flush().await;
            return true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn cuts_the_first_connection_at_its_byte_count_and_spares_the_next() -> Result<()> {
        let echo = TcpListener::bind("127.0.0.1:0").await?;
        let target = echo.local_addr()?;
        tokio::spawn(async move {
            while let Ok((mut s, _)) = echo.accept().await {
                tokio::spawn(async move {
                    let (mut r, mut w) = s.split();
                    let _ = tokio::io::copy(&mut r, &mut w).await;
                });
            }
        });
        let plan = vec![CutPlan {
            up: None,
            down: Some(10),
        }];
        let proxy = CuttingProxy::start(target, plan).await?;
        let addr = proxy.url.trim_start_matches("http://").to_string();

        let mut first = TcpStream::connect(&addr).await?;
        first.write_all(&[7u8; 64]).await?;
        let mut got = Vec::new();
        first.read_to_end(&mut got).await?;
        assert_eq!(got, vec![7u8; 10], "ten bytes back, then closed");
        assert_eq!(proxy.cuts().len(), 1);

        let mut second = TcpStream::connect(&addr).await?;
        second.write_all(&[9u8; 64]).await?;
        let mut back = vec![0u8; 64];
        second.read_exact(&mut back).await?;
        assert_eq!(back, vec![9u8; 64], "the next connection is intact");
        Ok(())
    }
}

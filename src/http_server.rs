//! The HTTP/1.1 accept loop. `axum::serve` sets no timer on its connections, so a client
//! that sends its headers a byte at a time (slowloris) or idles on a keep-alive connection
//! holds a socket forever; this loop gives every connection a header-read deadline, caps
//! the connections open at once, and shuts down gracefully. With TLS, every connection
//! first completes its handshake within the same deadline, with the certificate in force
//! when it was accepted (a reload changes only later connections).

use axum::extract::ConnectInfo;
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;

/// Limits on each connection.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// How long a client may take to send a request's headers; also how long an idle
    /// keep-alive connection is kept.
    pub header_read_timeout: Duration,
    /// Most connections served at once; further ones wait in the kernel's listen queue.
    pub max_connections: usize,
}

/// Serves `router` on `listener` (over TLS when `tls` is given) until `shutdown` resolves,
/// then stops accepting and waits for the open connections to finish their requests (the
/// caller bounds that wait). Handlers see the peer address as `ConnectInfo<SocketAddr>`
/// and, over TLS, what the client proved as [`crate::tls::ConnectionTls`].
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnectionLimits,
    tls: Option<Arc<crate::tls::ReloadableTls>>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let graceful = GracefulShutdown::new();
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    tokio::pin!(shutdown);
    loop {
        let slot = tokio::select! {
            s = slots.clone().acquire_owned() => s.expect("the semaphore is never closed"),
            _ = &mut shutdown => break,
        };
        let (stream, peer) = tokio::select! {
            a = listener.accept() => match a {
                Ok(a) => a,
                Err(e) => {
                    // Out of file descriptors, or a connection reset before accept: not
                    // fatal; wait a little so that a full descriptor table can drain.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let _ = stream.set_nodelay(true);
        let conn_router = router.clone();
        let service = move |conn_tls: Option<crate::tls::ConnectionTls>| {
            TowerToHyperService::new(tower::ServiceExt::map_request(
                conn_router.clone(),
                move |mut req: axum::http::Request<Incoming>| {
                    req.extensions_mut().insert(ConnectInfo(peer));
                    if let Some(t) = conn_tls {
                        req.extensions_mut().insert(t);
                    }
                    req
                },
            ))
        };
        let ended = move |r: hyper::Result<()>| {
            if let Err(e) = r {
                // A client that timed out on its headers or went away: routine.
                tracing::debug!(%peer, error = %e, "connection ended with an error");
            }
        };
        match &tls {
            None => {
                let conn =
                    graceful.watch(builder.serve_connection(TokioIo::new(stream), service(None)));
                tokio::spawn(async move {
                    ended(conn.await);
                    drop(slot);
                });
            }
            Some(tls) => {
                let acceptor = tls.acceptor();
                let (builder, watcher, service) =
                    (builder.clone(), graceful.watcher(), service.clone());
                let deadline = limits.header_read_timeout;
                tokio::spawn(async move {
                    let stream = match tokio::time::timeout(deadline, acceptor.accept(stream)).await
                    {
                        Ok(Ok(s)) => s,
                        Ok(Err(e)) => {
                            // Plain HTTP to the HTTPS port, an untrusting client, a scanner.
                            tracing::debug!(%peer, error = %e, "TLS handshake failed");
                            return;
                        }
                        Err(_) => {
                            tracing::debug!(%peer, "TLS handshake timed out");
                            return;
                        }
                    };
                    let client_certificate = stream
                        .get_ref()
                        .1
                        .peer_certificates()
                        .is_some_and(|c| !c.is_empty());
                    let conn = builder.serve_connection(
                        TokioIo::new(stream),
                        service(Some(crate::tls::ConnectionTls { client_certificate })),
                    );
                    ended(watcher.watch(conn).await);
                    drop(slot);
                });
            }
        }
    }
    drop(listener);
    graceful.shutdown().await;
    Ok(())
}

//! Slow and idle clients: timeouts close their connections, and a cap bounds how many are open.

use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::helpers::{slow_run, spawn_app_with};

/// Reads until the server closes the connection (end of stream or reset); how long it took.
async fn time_until_closed(stream: &mut TcpStream, limit: Duration) -> Duration {
    let start = Instant::now();
    let mut buffer = [0u8; 1024];
    loop {
        match tokio::time::timeout(limit, stream.read(&mut buffer)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return start.elapsed(),
            Ok(Ok(_)) => continue,
            Err(_) => panic!("the connection was still open after {limit:?}"),
        }
    }
}

#[tokio::test]
async fn an_idle_connection_is_closed_after_the_idle_timeout() {
    let app = spawn_app_with(|config| config.idle_timeout_seconds = 0.5).await;
    let mut idle = TcpStream::connect(app.address).await.unwrap();
    let waited = time_until_closed(&mut idle, Duration::from_secs(5)).await;
    assert!(waited >= Duration::from_millis(400), "{waited:?}");
    app.stop().await;
}

#[tokio::test]
async fn headers_sent_a_byte_at_a_time_are_cut_off_at_the_header_timeout() {
    let app = spawn_app_with(|config| {
        config.header_read_timeout_seconds = 1.0;
        config.idle_timeout_seconds = 30.0;
    })
    .await;
    let stream = TcpStream::connect(app.address).await.unwrap();
    let (mut reader, mut writer) = stream.into_split();
    // Bytes keep moving (so the idle timeout never fires), but the headers never end.
    let trickle = tokio::spawn(async move {
        for byte in b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: "
            .iter()
            .cycle()
        {
            if writer.write_all(&[*byte]).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    });
    let start = Instant::now();
    let mut buffer = [0u8; 1024];
    loop {
        match tokio::time::timeout(Duration::from_secs(10), reader.read(&mut buffer)).await {
            Ok(Ok(0)) | Ok(Err(_)) => break,
            Ok(Ok(_)) => continue,
            Err(_) => panic!("a slow header sender was still connected after 10 s"),
        }
    }
    let waited = start.elapsed();
    assert!(
        waited >= Duration::from_millis(800) && waited < Duration::from_secs(5),
        "{waited:?}"
    );
    trickle.abort();
    app.stop().await;
}

#[tokio::test]
async fn connections_over_the_cap_wait_and_probes_get_through_when_slots_free() {
    let app = spawn_app_with(|config| {
        config.max_connections = 3;
        config.idle_timeout_seconds = 1.0;
    })
    .await;
    let mut hogs = Vec::new();
    for _ in 0..3 {
        hogs.push(TcpStream::connect(app.address).await.unwrap());
    }
    let start = Instant::now();
    let response = reqwest::Client::new()
        .get(app.url("/healthz"))
        .timeout(Duration::from_secs(10))
        .send()
        .await
        .expect("the probe is answered once the idle connections are closed");
    assert_eq!(response.status(), 200);
    // The three idle connections held every slot until the idle timeout closed them.
    assert!(
        start.elapsed() >= Duration::from_millis(700),
        "{:?}",
        start.elapsed()
    );
    drop(hogs);
    app.stop().await;
}

#[tokio::test]
async fn event_streams_over_their_cap_get_503_with_retry_after() {
    let app = spawn_app_with(|config| config.max_event_streams = 1).await;
    let id = app.submit(&slow_run()).await;
    let first = app.get(&format!("/v1/runs/{id}/events")).await;
    assert_eq!(first.status(), 200);
    let second = app.get(&format!("/v1/runs/{id}/events")).await;
    assert_eq!(second.status(), 503);
    assert_eq!(second.headers()["retry-after"], "1");
    drop(first);
    // The slot comes back when the stream closes.
    let mut reopened = false;
    for _ in 0..50 {
        if app.get(&format!("/v1/runs/{id}/events")).await.status() == 200 {
            reopened = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(reopened);
    app.http
        .post(app.url(&format!("/v1/runs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    app.stop().await;
}

#[tokio::test]
async fn a_keep_alive_connection_is_closed_once_idle_after_its_request() {
    let app = spawn_app_with(|config| config.idle_timeout_seconds = 0.5).await;
    let mut stream = TcpStream::connect(app.address).await.unwrap();
    stream
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let mut buffer = [0u8; 1024];
    let read = stream.read(&mut buffer).await.unwrap();
    assert!(
        buffer[..read].starts_with(b"HTTP/1.1 200"),
        "{:?}",
        &buffer[..read]
    );
    let waited = time_until_closed(&mut stream, Duration::from_secs(5)).await;
    assert!(waited >= Duration::from_millis(400), "{waited:?}");
    app.stop().await;
}

#[tokio::test]
async fn a_stream_longer_than_the_idle_timeout_is_not_cut() {
    let app = spawn_app_with(|config| config.idle_timeout_seconds = 0.3).await;
    let id = app.submit(&slow_run()).await;
    let start = Instant::now();
    let events = app
        .get(&format!("/v1/runs/{id}/events"))
        .await
        .text()
        .await
        .expect("the whole stream");
    assert!(
        start.elapsed() > Duration::from_millis(600),
        "{:?}",
        start.elapsed()
    );
    assert!(events.contains("\"status\":\"done\""), "{events}");
    app.stop().await;
}

/// An HTTP/2 (h2c, prior knowledge) client on `stream`; the connection's driver ends when the
/// server closes the connection, and reports when.
async fn h2_client(
    stream: TcpStream,
) -> (
    h2::client::SendRequest<hyper::body::Bytes>,
    tokio::task::JoinHandle<Instant>,
) {
    let (client, connection) = h2::client::handshake(stream)
        .await
        .expect("an h2 handshake");
    let driver = tokio::spawn(async move {
        let _ = connection.await;
        Instant::now()
    });
    (client, driver)
}

fn h2_get(address: std::net::SocketAddr, path: &str) -> hyper::Request<()> {
    hyper::Request::get(format!("http://{address}{path}"))
        .body(())
        .unwrap()
}

#[tokio::test]
async fn a_trickled_grpc_body_fails_at_the_body_timeout() {
    let app = spawn_app_with(|config| {
        config.request_body_timeout_seconds = 1.0;
        config.idle_timeout_seconds = 30.0;
    })
    .await;
    let (client, _driver) = h2_client(TcpStream::connect(app.address).await.unwrap()).await;
    let mut client = client.ready().await.unwrap();
    let request = hyper::Request::post(format!(
        "http://{}/rovlab.v1.Experiments/SubmitRun",
        app.address
    ))
    .header("content-type", "application/grpc")
    .header("te", "trailers")
    .body(())
    .unwrap();
    let start = Instant::now();
    let (response, mut body) = client.send_request(request, false).unwrap();
    // A gRPC frame header announcing 100 bytes, then the bytes one every 200 ms.
    let trickle = tokio::spawn(async move {
        let mut bytes = vec![0u8, 0, 0, 0, 100];
        bytes.extend(std::iter::repeat_n(b' ', 100));
        for byte in bytes {
            if body
                .send_data(hyper::body::Bytes::from(vec![byte]), false)
                .is_err()
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    });
    let response = tokio::time::timeout(Duration::from_secs(10), response)
        .await
        .expect("a trickled body was still being read after 10 s")
        .expect("a response");
    let waited = start.elapsed();
    assert!(
        waited >= Duration::from_millis(800) && waited < Duration::from_secs(5),
        "{waited:?}"
    );
    let mut status = response.headers().get("grpc-status").cloned();
    if status.is_none() {
        let mut body = response.into_body();
        while body.data().await.is_some() {}
        status = body
            .trailers()
            .await
            .ok()
            .flatten()
            .and_then(|t| t.get("grpc-status").cloned());
    }
    let status = status.expect("a grpc-status");
    assert_ne!(status, "0", "the call must fail");
    trickle.abort();
    app.stop().await;
}

#[tokio::test]
async fn watch_run_shares_the_event_stream_cap_and_answers_resource_exhausted() {
    let app = spawn_app_with(|config| config.max_event_streams = 1).await;
    let id = app.submit(&slow_run()).await;
    let mut grpc = app.grpc().await;
    let watch = grpc
        .watch_run(rovlab_server::pb::WatchRunRequest { id: id.clone() })
        .await
        .expect("the first stream");
    // The gRPC stream holds the only slot: SSE is refused, and so is a second WatchRun.
    let sse = app.get(&format!("/v1/runs/{id}/events")).await;
    assert_eq!(sse.status(), 503);
    let refused = grpc
        .watch_run(rovlab_server::pb::WatchRunRequest { id: id.clone() })
        .await
        .expect_err("over the cap");
    assert_eq!(
        refused.code(),
        tonic::Code::ResourceExhausted,
        "{refused:?}"
    );
    assert_eq!(refused.metadata().get("retry-after").unwrap(), "1");
    drop(watch);
    let mut reopened = false;
    for _ in 0..50 {
        if grpc
            .watch_run(rovlab_server::pb::WatchRunRequest { id: id.clone() })
            .await
            .is_ok()
        {
            reopened = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(reopened, "the slot comes back when the stream is dropped");
    app.http
        .post(app.url(&format!("/v1/runs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    app.stop().await;
}

#[tokio::test]
async fn an_idle_http2_connection_is_closed_though_it_answers_pings() {
    let app = spawn_app_with(|config| {
        config.idle_timeout_seconds = 0.6;
        config.http2_keepalive_interval_seconds = 0.1;
        config.http2_keepalive_timeout_seconds = 5.0;
    })
    .await;
    let (client, driver) = h2_client(TcpStream::connect(app.address).await.unwrap()).await;
    let mut client = client.ready().await.unwrap();
    let (response, _) = client
        .send_request(h2_get(app.address, "/healthz"), true)
        .unwrap();
    let response = response.await.unwrap();
    assert_eq!(response.status(), 200);
    let mut body = response.into_body();
    while body.data().await.is_some() {}
    let idle_since = Instant::now();
    // The h2 client answers the server's pings; the connection is closed all the same.
    let closed = tokio::time::timeout(Duration::from_secs(5), driver)
        .await
        .expect("an idle HTTP/2 connection was still open after 5 s")
        .unwrap();
    let waited = closed - idle_since;
    assert!(waited >= Duration::from_millis(450), "{waited:?}");
    app.stop().await;
}

#[tokio::test]
async fn an_http2_peer_that_stops_answering_pings_is_dropped_mid_stream() {
    let app = spawn_app_with(|config| {
        config.idle_timeout_seconds = 30.0;
        config.http2_keepalive_interval_seconds = 0.2;
        config.http2_keepalive_timeout_seconds = 0.3;
    })
    .await;
    let id = app.submit(&slow_run()).await;
    // A proxy between the client and the server that can stop passing the client's bytes on
    // (so its ping acknowledgements never arrive) while keeping both sockets open.
    let proxy = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let proxy_address = proxy.local_addr().unwrap();
    let server_address = app.address;
    let (freeze, frozen) = tokio::sync::oneshot::channel::<()>();
    let relay = tokio::spawn(async move {
        let (client, _) = proxy.accept().await.unwrap();
        let server = TcpStream::connect(server_address).await.unwrap();
        let (mut client_in, mut client_out) = client.into_split();
        let (mut server_in, mut server_out) = server.into_split();
        let upstream = tokio::spawn(async move {
            let mut buffer = [0u8; 4096];
            tokio::pin!(frozen);
            loop {
                tokio::select! {
                    _ = &mut frozen => break,
                    read = client_in.read(&mut buffer) => match read {
                        Ok(0) | Err(_) => break,
                        Ok(n) => if server_out.write_all(&buffer[..n]).await.is_err() { break },
                    },
                }
            }
            // Hold the server side open, silent.
            std::future::pending::<()>().await;
            drop(server_out);
        });
        let _ = tokio::io::copy(&mut server_in, &mut client_out).await;
        upstream.abort();
        Instant::now()
    });
    let (client, _driver) = h2_client(TcpStream::connect(proxy_address).await.unwrap()).await;
    let mut client = client.ready().await.unwrap();
    let (response, _) = client
        .send_request(
            h2_get(server_address, &format!("/v1/runs/{id}/events")),
            true,
        )
        .unwrap();
    let response = response.await.unwrap();
    assert_eq!(response.status(), 200);
    let _stream = response.into_body();
    freeze.send(()).unwrap();
    let frozen_at = Instant::now();
    let closed = tokio::time::timeout(Duration::from_secs(5), relay)
        .await
        .expect("a peer that answers no pings was still connected after 5 s")
        .unwrap();
    // One interval to the ping and one timeout for its answer; well before the 1.8 s run ends.
    let waited = closed - frozen_at;
    assert!(waited < Duration::from_millis(1500), "{waited:?}");
    app.http
        .post(app.url(&format!("/v1/runs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    app.stop().await;
}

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

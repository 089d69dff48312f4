//! A full-resolution trace as a streamed REST body: the same bytes as the buffered JSON
//! (`TraceJson`) or CSV, written a block of rows at a time by a task that stops when the client
//! goes away, with at most a few blocks in flight, so memory stays bounded however long the trace.

use std::fmt::Write as _;

use axum::body::{Body, Bytes};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use crate::service::{ServiceError, TraceBlocks};

/// Blocks formatted ahead of the client.
const BLOCKS_IN_FLIGHT: usize = 2;

type Piece = Result<Bytes, std::io::Error>;

/// The body of `format=json`: `{"run_id":…,"channels":[{"name":…,"values":[…]},…]}`, channel by
/// channel, each in blocks.
pub fn json_body(blocks: TraceBlocks) -> Body {
    stream_body(blocks, |blocks, sender| async move {
        let plan = &blocks.plan;
        let rows = plan.end - plan.start;
        let mut head = String::from("{\"run_id\":");
        head.push_str(&serde_json::to_string(&plan.run.id).unwrap_or_default());
        let _ = write!(
            head,
            ",\"total_rows\":{},\"first_row\":{},\"selected_rows\":{rows},\"points\":{},\
             \"downsampled\":false,\"channels\":[",
            plan.info.row_count,
            plan.start,
            if plan.selected.is_empty() { 0 } else { rows },
        );
        send(&sender, head.into_bytes()).await?;
        let block = plan.block_rows(1);
        for (i, name) in plan.names().iter().enumerate() {
            let mut text = if i > 0 {
                String::from(",")
            } else {
                String::new()
            };
            text.push_str("{\"name\":");
            text.push_str(&serde_json::to_string(name).unwrap_or_default());
            text.push_str(",\"values\":[");
            send(&sender, text.into_bytes()).await?;
            let mut first = true;
            for start in (plan.start..plan.end).step_by(block) {
                let end = (start + block).min(plan.end);
                let values = blocks.rows(&[i], start, end).await?.remove(0);
                let mut out = Vec::with_capacity(values.len() * 20);
                for value in values {
                    if !first {
                        out.push(b',');
                    }
                    first = false;
                    let _ = serde_json::to_writer(&mut out, &value);
                }
                send(&sender, out).await?;
            }
            send(&sender, b"]}".to_vec()).await?;
        }
        send(&sender, b"]}".to_vec()).await
    })
}

/// The body of `format=csv`: a header of channel names, then one line per row.
pub fn csv_body(blocks: TraceBlocks) -> Body {
    stream_body(blocks, |blocks, sender| async move {
        let plan = &blocks.plan;
        let names = plan.names();
        send(&sender, format!("{}\n", names.join(",")).into_bytes()).await?;
        if names.is_empty() {
            return Ok(());
        }
        let all: Vec<usize> = (0..names.len()).collect();
        let block = plan.block_rows(names.len());
        for start in (plan.start..plan.end).step_by(block) {
            let end = (start + block).min(plan.end);
            let channels = blocks.rows(&all, start, end).await?;
            let mut out = String::with_capacity((end - start) * names.len() * 12);
            for row in 0..end - start {
                for (i, values) in channels.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    let _ = write!(out, "{}", values[row]);
                }
                out.push('\n');
            }
            send(&sender, out.into_bytes()).await?;
        }
        Ok(())
    })
}

/// Why a streamed body stopped early: the client left, or a block could not be read.
enum Stop {
    ClientGone,
    Failed(ServiceError),
}

impl From<ServiceError> for Stop {
    fn from(error: ServiceError) -> Self {
        Stop::Failed(error)
    }
}

async fn send(sender: &mpsc::Sender<Piece>, bytes: Vec<u8>) -> Result<(), Stop> {
    sender
        .send(Ok(Bytes::from(bytes)))
        .await
        .map_err(|_| Stop::ClientGone)
}

/// Runs `write` in its own task, its pieces becoming the body. A read error after the head was
/// sent can only end the body early (the status is gone): it is logged and the body is cut, so
/// the client sees a truncated response rather than a wrong one.
fn stream_body<F, Fut>(blocks: TraceBlocks, write: F) -> Body
where
    F: FnOnce(std::sync::Arc<TraceBlocks>, mpsc::Sender<Piece>) -> Fut + Send + 'static,
    Fut: std::future::Future<Output = Result<(), Stop>> + Send + 'static,
{
    let (sender, receiver) = mpsc::channel::<Piece>(BLOCKS_IN_FLIGHT);
    tokio::spawn(async move {
        let blocks = std::sync::Arc::new(blocks);
        if let Err(Stop::Failed(error)) = write(blocks.clone(), sender.clone()).await {
            tracing::error!(%error, run = %blocks.plan.run.id, "a streamed trace failed");
            let _ = sender
                .send(Err(std::io::Error::other(error.to_string())))
                .await;
        }
    });
    Body::from_stream(ReceiverStream::new(receiver))
}

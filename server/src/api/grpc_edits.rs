//! The gRPC side of deleting, renaming and retagging: messages to and from [`crate::service`].

use tonic::{Response, Status};

use super::error::to_status;
use crate::pb;
use crate::service::{Deleted, EditRequest, ServiceError};

/// A deletion's answer.
pub(super) fn deleted(
    deleted: Result<Deleted, ServiceError>,
) -> Result<Response<pb::Deleted>, Status> {
    let deleted = deleted.map_err(to_status)?;
    Ok(Response::new(pb::Deleted {
        id: deleted.id,
        run_ids: deleted.run_ids,
    }))
}

/// An update message's fields as an edit: an absent `tags` leaves the tags alone.
pub(super) fn edit(name: Option<String>, tags: Option<pb::TagList>) -> EditRequest {
    EditRequest {
        name,
        tags: tags.map(|list| list.tags),
    }
}

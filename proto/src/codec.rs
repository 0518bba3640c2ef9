//! The protobuf codec of every escape.v1 service: prost's, except for what a server does
//! with a body it cannot use.
//!
//! tonic's own codec answers an undecodable body with INTERNAL (as if the server were at
//! fault) and, on a stream, leaves the stream unusable. Here:
//!
//! - an undecodable body is INVALID_ARGUMENT naming the message type, and counted
//!   ([`undecodable_total`]);
//! - an `ActRequest` that cannot be used (undecodable, or larger than
//!   [`MAX_ACT_REQUEST_BYTES`]) is handed to the handler as a marked request
//!   ([`unusable_act_request`]), so that `Act` answers it INVALID_ARGUMENT and `ActStream`
//!   answers it in the stream (`ActResponse.error`) and goes on with the next message, as it
//!   does for any other bad request. The message was read whole (gRPC frames are
//!   length-prefixed), so the stream stays in step.
//!
//! What still ends a stream is the transport: a frame over the server's
//! `max_decoding_message_size` (tonic refuses it before the codec sees it, OUT_OF_RANGE),
//! a broken HTTP/2 connection, or a cancelled call.

use crate::v1::ActRequest;
use prost::Message;
use prost::bytes::Buf;
use std::any::{Any, TypeId};
use std::marker::PhantomData;
use std::sync::atomic::{AtomicU64, Ordering};
use tonic::Status;
use tonic::codec::{BufferSettings, DecodeBuf};
use tonic_prost::ProstEncoder;

/// The largest `ActRequest` the policy uses (a 100,000-beam scan is 400 KB); a larger one is
/// refused as a bad request, not as a broken stream.
pub const MAX_ACT_REQUEST_BYTES: usize = 1024 * 1024;

/// `ActRequest.mode` of a request that could not be decoded (never a valid `ActMode`).
pub const MODE_UNDECODABLE: i32 = i32::MIN;
/// `ActRequest.mode` of a request over [`MAX_ACT_REQUEST_BYTES`].
pub const MODE_OVERSIZE: i32 = i32::MIN + 1;

static UNDECODABLE: AtomicU64 = AtomicU64::new(0);

/// Messages this process received that it could not use (undecodable or oversize), all
/// services together.
pub fn undecodable_total() -> u64 {
    UNDECODABLE.load(Ordering::Relaxed)
}

/// Why `req` is not a request at all (the codec marked it), or None for a real request.
/// `seq` of a marked request holds the body's size in bytes.
pub fn unusable_act_request(req: &ActRequest) -> Option<String> {
    match req.mode {
        MODE_UNDECODABLE => Some(format!(
            "the request body ({} bytes) is not a valid escape.v1.ActRequest protobuf message",
            req.seq
        )),
        MODE_OVERSIZE => Some(format!(
            "the request body is {} bytes, at most {MAX_ACT_REQUEST_BYTES} (a 100,000-beam scan is 400 KB)",
            req.seq
        )),
        _ => None,
    }
}

/// The codec the generated services and clients use (`codec_path` in build.rs).
#[derive(Debug, Clone)]
pub struct Codec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for Codec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> tonic::codec::Codec for Codec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = Decoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::new(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        Decoder(PhantomData)
    }
}

/// Decodes a `U`; see the module docs for what happens to a body that is not one.
#[derive(Debug)]
pub struct Decoder<U>(PhantomData<U>);

fn marked<U: Default + 'static>(mode: i32, len: usize) -> U {
    let req = ActRequest { mode, seq: len as u64, ..ActRequest::default() };
    let any: Box<dyn Any> = Box::new(req);
    any.downcast::<U>().map(|b| *b).unwrap_or_default()
}

impl<U: Message + Default + 'static> tonic::codec::Decoder for Decoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let len = buf.remaining();
        // The whole body is taken, whatever happens: the next frame starts after it.
        let body = buf.copy_to_bytes(len);
        let is_act = TypeId::of::<U>() == TypeId::of::<ActRequest>();
        if is_act && len > MAX_ACT_REQUEST_BYTES {
            UNDECODABLE.fetch_add(1, Ordering::Relaxed);
            return Ok(Some(marked(MODE_OVERSIZE, len)));
        }
        match U::decode(body) {
            Ok(m) => Ok(Some(m)),
            Err(e) => {
                UNDECODABLE.fetch_add(1, Ordering::Relaxed);
                let name = std::any::type_name::<U>().rsplit("::").next().unwrap_or("message");
                tracing::debug!("undecodable {name} ({len} bytes): {e}");
                if is_act {
                    Ok(Some(marked(MODE_UNDECODABLE, len)))
                } else {
                    Err(Status::invalid_argument(format!(
                        "the request body ({len} bytes) is not a valid escape.v1.{name} protobuf message: {e}"
                    )))
                }
            }
        }
    }
}

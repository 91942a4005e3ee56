//! The gRPC codec every SageNav service uses: prost messages, decoded from one
//! contiguous slice.
//!
//! tonic's own prost codec decodes through its `DecodeBuf`, and prost then reads a
//! packed `repeated float` one value at a time through that buffer's `advance`. The
//! policy's act request carries about 20,000 floats (F_v and the graph's node inputs),
//! so over loopback that per-value bookkeeping cost more than the network it feeds
//! (`perf`: 0.6 ms of a 6 ms step; README, *The control loop over gRPC*). The bytes
//! tonic hands a decoder are one contiguous buffer, so this codec decodes from that
//! slice, where reading a float is a bounds check and a load, and reserves room for the
//! whole message before encoding it. The wire format is unchanged: any gRPC client or
//! server interoperates with it.

use std::marker::PhantomData;

use prost::bytes::Buf;
use prost::Message;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::Status;

/// Initial size of a call's encode and decode buffers: the act request (about 80 kB)
/// fits without regrowing.
const BUFFER_BYTES: usize = 128 << 10;
/// tonic flushes an encoded stream once its buffer holds this much.
const YIELD_BYTES: usize = 512 << 10;

fn settings() -> BufferSettings {
    BufferSettings::new(BUFFER_BYTES, YIELD_BYTES)
}

/// A prost codec that decodes from a contiguous slice (module doc).
#[derive(Debug)]
pub struct SliceCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for SliceCodec<T, U> {
    fn default() -> Self {
        SliceCodec(PhantomData)
    }
}

impl<T, U> Clone for SliceCodec<T, U> {
    fn clone(&self) -> Self {
        SliceCodec(PhantomData)
    }
}

impl<T, U> Codec for SliceCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = SliceEncoder<T>;
    type Decoder = SliceDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        SliceEncoder(PhantomData)
    }

    fn decoder(&mut self) -> Self::Decoder {
        SliceDecoder(PhantomData)
    }
}

/// Encodes `T` straight into tonic's buffer, reserved for the message's length first.
#[derive(Debug)]
pub struct SliceEncoder<T>(PhantomData<T>);

impl<T: Message> Encoder for SliceEncoder<T> {
    type Item = T;
    type Error = Status;

    fn encode(&mut self, item: T, buf: &mut EncodeBuf<'_>) -> Result<(), Status> {
        // Room for the whole message first, so encoding never regrows the buffer.
        buf.reserve(item.encoded_len());
        item.encode(buf).map_err(|e| Status::internal(format!("encoding a message: {e}")))
    }

    fn buffer_settings(&self) -> BufferSettings {
        settings()
    }
}

/// Decodes `U` from the contiguous bytes of one message.
#[derive(Debug)]
pub struct SliceDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for SliceDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let len = buf.remaining();
        let decoded = if buf.chunk().len() == len {
            let item = U::decode(buf.chunk());
            buf.advance(len);
            item
        } else {
            // Not contiguous (tonic does not do this today): decode through the buffer.
            U::decode(buf)
        };
        // As tonic's codec does: a message that does not parse is INTERNAL.
        decoded.map(Some).map_err(|e| Status::internal(e.to_string()))
    }

    fn buffer_settings(&self) -> BufferSettings {
        settings()
    }
}

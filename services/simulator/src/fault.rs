//! Network faults for tests of SageNav's gRPC clients, over real sockets.

use std::net::SocketAddr;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// A TCP proxy to `server` that passes the server's HTTP/2 frames on until the first
/// response's HEADERS frame, then drops everything the server sends while still passing
/// the client's bytes on: a network cut that lands after a response's headers and
/// before its body. Returns the address to connect to instead of `server`.
pub async fn cut_after_response_headers(server: SocketAddr) -> std::io::Result<SocketAddr> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    tokio::spawn(async move {
        while let Ok((client, _)) = listener.accept().await {
            let Ok(upstream) = tokio::net::TcpStream::connect(server).await else { continue };
            let (mut from_client, mut to_client) = client.into_split();
            let (mut from_server, mut to_server) = upstream.into_split();
            tokio::spawn(async move {
                let _ = tokio::io::copy(&mut from_client, &mut to_server).await;
            });
            tokio::spawn(async move {
                let (mut buf, mut cut) = (Vec::new(), false);
                let mut chunk = [0u8; 16 * 1024];
                while let Ok(n) = from_server.read(&mut chunk).await {
                    if n == 0 {
                        break;
                    }
                    buf.extend_from_slice(&chunk[..n]);
                    // Whole frames: a 9-byte header (24-bit length, type, flags, stream id).
                    while buf.len() >= 9 {
                        let len = 9 + (usize::from(buf[0]) << 16 | usize::from(buf[1]) << 8 | usize::from(buf[2]));
                        if buf.len() < len {
                            break;
                        }
                        let frame: Vec<u8> = buf.drain(..len).collect();
                        let stream = u32::from_be_bytes([frame[5], frame[6], frame[7], frame[8]]) & 0x7fff_ffff;
                        if !cut {
                            if to_client.write_all(&frame).await.is_err() {
                                return;
                            }
                            cut = frame[3] == 0x1 && stream != 0;
                        }
                    }
                }
            });
        }
    });
    Ok(addr)
}

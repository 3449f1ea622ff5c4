//! The server's side of closing a connection so that the client always reads what the server
//! said last (RFC 6455 §7.1.1, §5.5.1): after a close frame (1009 for an oversized message,
//! 1002, 1007, 1001 at shutdown) or an HTTP refusal (401, 426), keep reading and discarding
//! what the client still sends, within a byte and a time bound, until its close frame or EOF,
//! and only then close the socket.
//!
//! Why: closing a TCP socket that still has unread bytes in its receive buffer makes the kernel
//! send a reset, and a reset can reach the client before it has read the close frame, so it
//! sees "connection reset" instead of 1009. A client that is still sending an oversized message
//! cannot read our close frame until it has finished sending, so the server must read the rest.
//!
//! The [`FrameTracker`] follows frame boundaries in the client's byte stream as the bytes pass
//! (it never decodes payloads), which is what lets the drain recognize the client's close frame
//! after the websocket layer has given up on an oversized frame part-way through it.
//!
//! What it does not do: parse messages (the websocket layer does) or bound anything but the
//! drain; the message-size limit itself is the websocket layer's.

use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::TcpStream;

/// Bounds of the drain after a server-initiated close.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Linger {
    /// Longest time spent waiting for the client's close frame or EOF.
    pub time: Duration,
    /// Most bytes read and discarded.
    pub bytes: u64,
}

/// How a drain ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LingerEnd {
    /// The client's close frame has been read (the closing handshake completed).
    ClientClosed,
    /// The client closed its side of the TCP connection.
    Eof,
    /// The byte bound was reached first; the client may see a reset.
    ByteBound,
    /// The time bound was reached first; the client may see a reset.
    TimeBound,
    /// Reading failed (the client reset the connection).
    ReadError,
}

/// Follows websocket frame boundaries in a client-to-server byte stream (RFC 6455 §5.2) and
/// remembers whether a complete close frame (opcode 0x8) has gone by.
#[derive(Debug, Clone, Default)]
pub struct FrameTracker {
    header: [u8; 14],
    header_len: usize,
    /// Payload bytes left of the current frame, once its header is complete.
    payload_left: Option<u64>,
    opcode: u8,
    close_seen: bool,
}

impl FrameTracker {
    /// Whether a complete close frame has passed.
    pub fn close_seen(&self) -> bool {
        self.close_seen
    }

    /// The full header size, once the first two bytes are known.
    fn header_size(&self) -> Option<usize> {
        (self.header_len >= 2).then(|| {
            let masked = self.header[1] & 0x80 != 0;
            let extended = match self.header[1] & 0x7f {
                126 => 2,
                127 => 8,
                _ => 0,
            };
            2 + extended + if masked { 4 } else { 0 }
        })
    }

    fn payload_len(&self) -> u64 {
        match self.header[1] & 0x7f {
            126 => u64::from(u16::from_be_bytes([self.header[2], self.header[3]])),
            127 => u64::from_be_bytes(self.header[2..10].try_into().expect("8 bytes")),
            n => u64::from(n),
        }
    }

    fn frame_done(&mut self) {
        if self.opcode == 0x8 {
            self.close_seen = true;
        }
        self.header_len = 0;
        self.payload_left = None;
    }

    /// Account for `bytes`, the next bytes of the stream.
    pub fn feed(&mut self, mut bytes: &[u8]) {
        while !bytes.is_empty() {
            match self.payload_left {
                Some(left) => {
                    let take = left.min(bytes.len() as u64);
                    bytes = &bytes[take as usize..];
                    self.payload_left = Some(left - take);
                    if left == take {
                        self.frame_done();
                    }
                }
                None => {
                    let want = self.header_size().unwrap_or(2);
                    let take = (want - self.header_len).min(bytes.len());
                    self.header[self.header_len..self.header_len + take]
                        .copy_from_slice(&bytes[..take]);
                    self.header_len += take;
                    bytes = &bytes[take..];
                    if self.header_size() == Some(self.header_len) {
                        self.opcode = self.header[0] & 0x0f;
                        match self.payload_len() {
                            0 => self.frame_done(),
                            n => self.payload_left = Some(n),
                        }
                    }
                }
            }
        }
    }
}

/// The client's socket as the websocket layer sees it: first the bytes already read with the
/// HTTP head (replayed), then the socket; every byte after the HTTP head passes through a
/// [`FrameTracker`].
pub(crate) struct ClientStream {
    head: Vec<u8>,
    pos: usize,
    /// Where the websocket frames start in `head` (just after the blank line).
    frames_from: usize,
    inner: TcpStream,
    tracker: FrameTracker,
}

impl ClientStream {
    /// `head` is what was read from `inner` so far, the HTTP head and perhaps more.
    pub(crate) fn new(head: Vec<u8>, inner: TcpStream) -> Self {
        let frames_from = head
            .windows(4)
            .position(|w| w == b"\r\n\r\n")
            .map_or(head.len(), |p| p + 4);
        Self {
            head,
            pos: 0,
            frames_from,
            inner,
            tracker: FrameTracker::default(),
        }
    }
}

impl AsyncRead for ClientStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = &mut *self;
        if this.pos < this.head.len() {
            let n = buf.remaining().min(this.head.len() - this.pos);
            let (start, end) = (this.pos, this.pos + n);
            buf.put_slice(&this.head[start..end]);
            if end > this.frames_from {
                this.tracker
                    .feed(&this.head[start.max(this.frames_from)..end]);
            }
            this.pos = end;
            return Poll::Ready(Ok(()));
        }
        let before = buf.filled().len();
        let polled = Pin::new(&mut this.inner).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = polled {
            this.tracker.feed(&buf.filled()[before..]);
        }
        polled
    }
}

impl AsyncWrite for ClientStream {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

impl LingerEnd {
    /// Whether the client finished its side (close frame or EOF): nothing was left unread,
    /// so no reset.
    pub fn is_clean(self) -> bool {
        matches!(self, LingerEnd::ClientClosed | LingerEnd::Eof)
    }
}

/// Read and discard from `stream` until `done(stream)`, EOF, or a bound of `linger`.
async fn discard<S: AsyncRead + Unpin>(
    stream: &mut S,
    linger: Linger,
    done: impl Fn(&S) -> bool,
) -> LingerEnd {
    let deadline = tokio::time::Instant::now() + linger.time;
    let mut buf = vec![0u8; 64 << 10];
    let mut read = 0u64;
    loop {
        if done(stream) {
            return LingerEnd::ClientClosed;
        }
        if read >= linger.bytes {
            return LingerEnd::ByteBound;
        }
        let want = buf.len().min((linger.bytes - read) as usize);
        match tokio::time::timeout_at(deadline, stream.read(&mut buf[..want])).await {
            Err(_) => return LingerEnd::TimeBound,
            Ok(Ok(0)) => return LingerEnd::Eof,
            Ok(Ok(n)) => read += n as u64,
            Ok(Err(_)) => return LingerEnd::ReadError,
        }
    }
}

/// Shut our side down (FIN), within a second.
async fn shutdown<S: AsyncWrite + Unpin>(stream: &mut S) {
    let _ = tokio::time::timeout(Duration::from_secs(1), stream.shutdown()).await;
}

/// After our close frame has been sent: read and discard until the client's close frame, EOF
/// or a bound, then shut our side down (FIN), so that nothing unread is left to cause a reset.
pub(crate) async fn drain(stream: &mut ClientStream, linger: Linger) -> LingerEnd {
    let end = discard(stream, linger, |s| s.tracker.close_seen()).await;
    shutdown(stream).await;
    end
}

/// After an HTTP refusal has been written: shut our side down, then read and discard until the
/// client's EOF or a bound (a request body, or frames the client sent before reading the
/// refusal, would otherwise be unread at close).
pub(crate) async fn drain_http<S: AsyncRead + AsyncWrite + Unpin>(
    stream: &mut S,
    linger: Linger,
) -> LingerEnd {
    shutdown(stream).await;
    discard(stream, linger, |_| false).await
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A masked client frame header.
    fn header(opcode: u8, len: u64) -> Vec<u8> {
        let mut h = vec![0x80 | opcode];
        match len {
            0..=125 => h.push(0x80 | len as u8),
            126..=0xffff => {
                h.push(0x80 | 126);
                h.extend_from_slice(&(len as u16).to_be_bytes());
            }
            _ => {
                h.push(0x80 | 127);
                h.extend_from_slice(&len.to_be_bytes());
            }
        }
        h.extend_from_slice(&[1, 2, 3, 4]);
        h
    }

    fn stream() -> Vec<u8> {
        let mut s = Vec::new();
        for len in [0u64, 5, 125, 126, 70_000, 300] {
            s.extend(header(0x2, len));
            s.extend(std::iter::repeat_n(0x88, len as usize)); // payload bytes that look like a close opcode
        }
        s.extend(header(0x9, 3)); // a ping
        s.extend([7, 7, 7]);
        s
    }

    #[test]
    fn data_frames_of_every_length_encoding_are_not_a_close() {
        let mut t = FrameTracker::default();
        t.feed(&stream());
        assert!(!t.close_seen());
        assert_eq!((t.header_len, t.payload_left), (0, None), "at a boundary");
    }

    #[test]
    fn a_close_frame_is_seen_only_when_complete_whatever_the_chunking() {
        let mut all = stream();
        all.extend(header(0x8, 2));
        all.extend([0x03, 0xe8]);
        for chunk in [1, 2, 3, 7, 4096, all.len()] {
            let mut t = FrameTracker::default();
            let (body, last) = all.split_at(all.len() - 1);
            for c in body.chunks(chunk) {
                t.feed(c);
            }
            assert!(!t.close_seen(), "chunk {chunk}: not before its last byte");
            t.feed(last);
            assert!(t.close_seen(), "chunk {chunk}");
        }
    }

    #[test]
    fn an_empty_close_frame_counts() {
        let mut t = FrameTracker::default();
        t.feed(&header(0x2, 1 << 40)[..]);
        assert_eq!(t.payload_left, Some(1 << 40), "64-bit length");
        let mut t = FrameTracker::default();
        t.feed(&header(0x8, 0));
        assert!(t.close_seen());
    }
}

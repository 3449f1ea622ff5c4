//! A check of a parquet file's page headers against its footer and its size, run before the
//! parquet crate decodes any page of the columns about to be read.
//!
//! parquet 60.2 trusts two sizes of a page header before it can find out that they are wrong:
//! it reads `compressed_page_size` bytes into a buffer reserved up front, and it reserves
//! `uncompressed_page_size` bytes for the decompressed page. A corrupt header in a 5 KB file
//! can therefore make it reserve 2 GB. This module walks every page header of the column
//! chunks that will be read (the Thrift compact encoding of `PageHeader`, read without
//! allocating) and refuses a page that does not lie inside its column chunk, a column chunk
//! that does not lie inside the file, and a page that claims to decompress to more than its
//! codec can produce from its compressed bytes.
//!
//! It checks sizes only; everything else about the pages is left to the parquet crate.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};

use parquet::basic::Compression;
use parquet::file::metadata::{ColumnChunkMetaData, ParquetMetaData};

/// The most snappy can expand its input: its densest element, a copy with a two-byte offset,
/// writes 64 bytes from 3, and a stream starts with a literal, so output ≤ 22 × input.
const SNAPPY_MAX_EXPANSION: u64 = 22;

/// Under a codec without a tight bound (none is compiled in today), a page may claim this
/// much uncompressed whatever its compressed size ...
const UNBOUNDED_CODEC_FLOOR: u64 = 32 << 20;

/// ... or this many times its compressed size (parquet's encodings leave little for a general
/// compressor to take beyond it).
const MAX_EXPANSION: u64 = 128;

/// Nesting deeper than this in a page header is refused (real headers nest three deep).
const MAX_DEPTH: usize = 16;

/// Check the page headers of every column chunk whose leaf column passes `read_leaf`, in every
/// row group. The error is a sentence naming the column, the row group and the byte offset.
pub(crate) fn check_page_sizes(
    file: &File,
    file_len: u64,
    metadata: &ParquetMetaData,
    read_leaf: impl Fn(usize) -> bool,
) -> Result<(), String> {
    let mut reader = BufReader::with_capacity(8 * 1024, file);
    for (group, row_group) in metadata.row_groups().iter().enumerate() {
        for (leaf, chunk) in row_group.columns().iter().enumerate() {
            if read_leaf(leaf) {
                check_chunk(&mut reader, file_len, chunk).map_err(|why| {
                    format!(
                        "column `{}` of row group {group}: {why}; the file is corrupt",
                        chunk.column_path().string()
                    )
                })?;
            }
        }
    }
    Ok(())
}

fn check_chunk(
    reader: &mut BufReader<&File>,
    file_len: u64,
    chunk: &ColumnChunkMetaData,
) -> Result<(), String> {
    let start = chunk
        .dictionary_page_offset()
        .unwrap_or_else(|| chunk.data_page_offset());
    let len = chunk.compressed_size();
    let end = u64::try_from(start)
        .ok()
        .zip(u64::try_from(len).ok())
        .and_then(|(s, l)| s.checked_add(l))
        .filter(|&end| end <= file_len)
        .ok_or_else(|| {
            format!(
                "the footer puts its chunk at byte {start} with {len} bytes, outside the \
                 file's {file_len} bytes"
            )
        })?;
    let start = start as u64;
    let codec = chunk.compression();
    let mut pos = start;
    while pos < end {
        reader
            .seek(SeekFrom::Start(pos))
            .map_err(|e| format!("cannot seek to its page at byte {pos}: {e}"))?;
        let mut header = Counted {
            inner: reader.by_ref().take(end - pos),
            read: 0,
        };
        let sizes = read_page_sizes(&mut header)
            .map_err(|why| format!("the page header at byte {pos} is unreadable ({why})"))?;
        let (uncompressed, compressed) = (sizes.uncompressed, sizes.compressed);
        let body = pos + header.read;
        if compressed < 0 || body + compressed as u64 > end {
            return Err(format!(
                "the page at byte {pos} claims {compressed} bytes, beyond its chunk's end at \
                 byte {end}"
            ));
        }
        if uncompressed < 0 {
            return Err(format!(
                "the page at byte {pos} claims a negative uncompressed size ({uncompressed})"
            ));
        }
        let (uncompressed, compressed) = (uncompressed as u64, compressed as u64);
        let most = match codec {
            // Not decompressed: the size is never used to reserve memory.
            Compression::UNCOMPRESSED => u64::MAX,
            Compression::SNAPPY => compressed.saturating_mul(SNAPPY_MAX_EXPANSION),
            _ => compressed
                .saturating_mul(MAX_EXPANSION)
                .max(UNBOUNDED_CODEC_FLOOR),
        };
        if uncompressed > most {
            return Err(format!(
                "the page at byte {pos} claims {uncompressed} bytes uncompressed from \
                 {compressed} compressed, more than {codec} can produce (at most {most})"
            ));
        }
        pos = body + compressed;
    }
    Ok(())
}

/// A reader that counts the bytes taken from it (the header's length).
struct Counted<R> {
    inner: R,
    read: u64,
}

impl<R: Read> Counted<R> {
    fn byte(&mut self) -> Result<u8, String> {
        let mut b = [0u8; 1];
        self.inner
            .read_exact(&mut b)
            .map_err(|_| "it runs past its column chunk".to_string())?;
        self.read += 1;
        Ok(b[0])
    }

    fn skip(&mut self, n: u64) -> Result<(), String> {
        let skipped = std::io::copy(&mut (&mut self.inner).take(n), &mut std::io::sink())
            .map_err(|e| e.to_string())?;
        self.read += skipped;
        if skipped == n {
            Ok(())
        } else {
            Err("it runs past its column chunk".into())
        }
    }

    fn varint(&mut self) -> Result<u64, String> {
        let mut value = 0u64;
        for shift in (0..70).step_by(7) {
            let b = self.byte()?;
            value |= u64::from(b & 0x7f).checked_shl(shift).unwrap_or(0);
            if b & 0x80 == 0 {
                return Ok(value);
            }
        }
        Err("a varint longer than 10 bytes".into())
    }

    fn zigzag_i32(&mut self) -> Result<i64, String> {
        let v = self.varint()?;
        let v = ((v >> 1) as i64) ^ -((v & 1) as i64);
        i32::try_from(v)
            .map(i64::from)
            .map_err(|_| format!("{v} does not fit an i32"))
    }
}

/// The two sizes of a `PageHeader` (fields 2 and 3, both required).
struct PageSizes {
    uncompressed: i64,
    compressed: i64,
}

// Thrift compact protocol type codes.
const BOOL_TRUE: u8 = 1;
const BOOL_FALSE: u8 = 2;
const BYTE: u8 = 3;
const I16: u8 = 4;
const I32: u8 = 5;
const I64: u8 = 6;
const DOUBLE: u8 = 7;
const BINARY: u8 = 8;
const LIST: u8 = 9;
const SET: u8 = 10;
const MAP: u8 = 11;
const STRUCT: u8 = 12;

fn read_page_sizes<R: Read>(r: &mut Counted<R>) -> Result<PageSizes, String> {
    let (mut uncompressed, mut compressed) = (None, None);
    let mut field: i64 = 0;
    loop {
        let head = r.byte()?;
        let kind = head & 0x0f;
        if kind == 0 {
            break;
        }
        let delta = head >> 4;
        field = if delta == 0 {
            r.zigzag_i32()?
        } else {
            field + i64::from(delta)
        };
        match (field, kind) {
            (2, I32) => uncompressed = Some(r.zigzag_i32()?),
            (3, I32) => compressed = Some(r.zigzag_i32()?),
            (2 | 3, _) => return Err(format!("field {field} has type {kind}, not i32")),
            _ => skip_value(r, kind, 0)?,
        }
    }
    match (uncompressed, compressed) {
        (Some(uncompressed), Some(compressed)) => Ok(PageSizes {
            uncompressed,
            compressed,
        }),
        _ => Err("uncompressed_page_size or compressed_page_size is missing".into()),
    }
}

fn skip_value<R: Read>(r: &mut Counted<R>, kind: u8, depth: usize) -> Result<(), String> {
    if depth > MAX_DEPTH {
        return Err(format!("nested deeper than {MAX_DEPTH}"));
    }
    match kind {
        BOOL_TRUE | BOOL_FALSE => Ok(()),
        BYTE => r.byte().map(drop),
        I16 | I32 | I64 => r.varint().map(drop),
        DOUBLE => r.skip(8),
        BINARY => {
            let n = r.varint()?;
            r.skip(n)
        }
        LIST | SET => {
            let head = r.byte()?;
            let n = match head >> 4 {
                15 => r.varint()?,
                n => u64::from(n),
            };
            // Every element takes at least one byte, so a huge count ends at the chunk's end.
            for _ in 0..n {
                skip_element(r, head & 0x0f, depth)?;
            }
            Ok(())
        }
        MAP => {
            let n = r.varint()?;
            if n == 0 {
                return Ok(());
            }
            let types = r.byte()?;
            for _ in 0..n {
                skip_element(r, types >> 4, depth)?;
                skip_element(r, types & 0x0f, depth)?;
            }
            Ok(())
        }
        STRUCT => loop {
            let head = r.byte()?;
            let kind = head & 0x0f;
            if kind == 0 {
                return Ok(());
            }
            if head >> 4 == 0 {
                r.zigzag_i32()?;
            }
            skip_value(r, kind, depth + 1)?;
        },
        other => Err(format!("unknown thrift type {other}")),
    }
}

/// In a collection a boolean is a byte of its own, unlike in a field header.
fn skip_element<R: Read>(r: &mut Counted<R>, kind: u8, depth: usize) -> Result<(), String> {
    match kind {
        BOOL_TRUE | BOOL_FALSE => r.byte().map(drop),
        _ => skip_value(r, kind, depth + 1),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An i32 in the compact protocol: zig-zag, then a varint.
    fn zigzag(v: i32) -> Vec<u8> {
        let mut z = ((v << 1) ^ (v >> 31)) as u32;
        let mut out = Vec::new();
        while z >= 0x80 {
            out.push((z as u8 & 0x7f) | 0x80);
            z >>= 7;
        }
        out.push(z as u8);
        out
    }

    /// A compact-protocol `PageHeader`: type DATA_PAGE, the two sizes, a crc, and a nested
    /// `DataPageHeader` with a statistics struct holding a binary and a list.
    fn header(uncompressed: i32, compressed: i32) -> Vec<u8> {
        let mut h = vec![0x15];
        h.extend(zigzag(0));
        h.push(0x15);
        h.extend(zigzag(uncompressed));
        h.push(0x15);
        h.extend(zigzag(compressed));
        h.push(0x15); // crc
        h.extend(zigzag(-7));
        h.push(0x1c); // field 5: DataPageHeader
        h.push(0x15);
        h.extend(zigzag(3)); // num_values
        h.push(0x15);
        h.extend(zigzag(0));
        h.push(0x3c); // field 5 again, delta 3 from 2: statistics
        h.extend([0x18, 3, b'a', b'b', b'c']); // binary max
        h.push(0x19); // list of i32
        h.push(0x25);
        h.extend(zigzag(1));
        h.extend(zigzag(2));
        h.push(0x11); // bool true
        h.push(0); // end statistics
        h.push(0); // end DataPageHeader
        h.push(0); // end PageHeader
        h
    }

    fn sizes(bytes: &[u8]) -> Result<(i64, i64, u64), String> {
        let mut r = Counted {
            inner: bytes,
            read: 0,
        };
        let s = read_page_sizes(&mut r)?;
        Ok((s.uncompressed, s.compressed, r.read))
    }

    #[test]
    fn page_header_sizes_are_read_and_nested_fields_skipped() {
        let h = header(1000, 250);
        let mut with_body = h.clone();
        with_body.extend([9u8; 4]);
        assert_eq!(sizes(&with_body).unwrap(), (1000, 250, h.len() as u64));
        assert_eq!(sizes(&header(-1, 2_037_793_035)).unwrap().1, 2_037_793_035);
    }

    /// A snappy parquet file of one float column in two pages, and its footer.
    fn snappy_file(dir: &std::path::Path) -> (Vec<u8>, ParquetMetaData) {
        use arrow_array::{Float32Array, RecordBatch};
        use parquet::arrow::ArrowWriter;
        use parquet::file::properties::WriterProperties;
        use std::sync::Arc;

        let values: Vec<f32> = (0..4000).map(|i| (i % 97) as f32).collect();
        let batch = RecordBatch::try_from_iter([(
            "x",
            Arc::new(Float32Array::from(values)) as arrow_array::ArrayRef,
        )])
        .unwrap();
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_dictionary_enabled(false)
            .set_data_page_row_count_limit(2000)
            .set_write_batch_size(1000)
            .build();
        let path = dir.join("x.parquet");
        let mut writer =
            ArrowWriter::try_new(File::create(&path).unwrap(), batch.schema(), Some(props))
                .unwrap();
        writer.write(&batch).unwrap();
        writer.close().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let metadata = parquet::file::metadata::ParquetMetaDataReader::new()
            .parse_and_finish(&bytes::Bytes::from(bytes.clone()))
            .unwrap();
        (bytes, metadata)
    }

    /// `bytes` with the page header at `at` rewritten with other sizes (writers put fields 1–3
    /// first, each a one-byte field header and a varint).
    fn with_sizes(bytes: &[u8], at: usize, uncompressed: i32, compressed: i32) -> Vec<u8> {
        let varint_end = |mut i: usize| {
            while bytes[i] & 0x80 != 0 {
                i += 1;
            }
            i + 1
        };
        assert_eq!(&bytes[at..at + 1], &[0x15]);
        let after_type = varint_end(at + 1);
        assert_eq!(bytes[after_type], 0x15);
        let after_uncompressed = varint_end(after_type + 1);
        assert_eq!(bytes[after_uncompressed], 0x15);
        let after_compressed = varint_end(after_uncompressed + 1);
        let mut out = bytes[..after_type].to_vec();
        for v in [uncompressed, compressed] {
            out.push(0x15);
            out.extend(zigzag(v));
        }
        out.extend_from_slice(&bytes[after_compressed..]);
        out
    }

    fn check(
        bytes: &[u8],
        metadata: &ParquetMetaData,
        dir: &std::path::Path,
    ) -> Result<(), String> {
        let path = dir.join("y.parquet");
        std::fs::write(&path, bytes).unwrap();
        let file = File::open(&path).unwrap();
        check_page_sizes(&file, bytes.len() as u64, metadata, |_| true)
    }

    #[test]
    fn a_page_that_claims_more_than_its_chunk_or_its_codec_allows_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let (bytes, metadata) = snappy_file(dir.path());
        check(&bytes, &metadata, dir.path()).unwrap();
        let chunk = metadata.row_group(0).column(0);
        let first = chunk.data_page_offset() as usize;
        let (real_uncompressed, real_compressed, header_len) = sizes(&bytes[first..]).unwrap();
        // The walk went past the first page.
        assert!(
            first as u64 + header_len + (real_compressed as u64)
                < (first as i64 + chunk.compressed_size()) as u64
        );

        let big = with_sizes(&bytes, first, 2_037_793_035, real_compressed as i32);
        let err = check(&big, &metadata, dir.path()).unwrap_err();
        assert!(
            err.contains("column `x` of row group 0")
                && err.contains(&format!(
                    "claims 2037793035 bytes uncompressed from {real_compressed} compressed"
                ))
                && err.contains("SNAPPY"),
            "{err}"
        );
        let long = with_sizes(&bytes, first, real_uncompressed as i32, 1 << 30);
        let err = check(&long, &metadata, dir.path()).unwrap_err();
        assert!(
            err.contains("claims 1073741824 bytes, beyond its chunk's end"),
            "{err}"
        );
        let negative = with_sizes(&bytes, first, -5, real_compressed as i32);
        let err = check(&negative, &metadata, dir.path()).unwrap_err();
        assert!(err.contains("negative uncompressed size (-5)"), "{err}");
        // A footer whose chunk runs past the end of the file.
        let cut = &bytes[..first + 10];
        let err = check(cut, &metadata, dir.path()).unwrap_err();
        assert!(err.contains("outside the file's"), "{err}");
    }

    #[test]
    fn a_truncated_or_malformed_header_is_refused() {
        let h = header(10, 10);
        for cut in 0..h.len() {
            assert!(sizes(&h[..cut]).is_err(), "cut at {cut} was accepted");
        }
        // Uncompressed size of the wrong type.
        assert!(
            sizes(&[0x15, 0, 0x16, 2, 0x15, 2, 0])
                .unwrap_err()
                .contains("field 2")
        );
        // A list claiming 2^60 elements ends at the input's end, not after 2^60 steps.
        let mut huge = vec![0x15, 0, 0x49, 0xf5];
        huge.extend([0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x10]);
        assert!(sizes(&huge).is_err());
        // Nesting is bounded.
        let mut deep = vec![0x1c];
        deep.extend(std::iter::repeat_n(0x1c, 40));
        assert!(sizes(&deep).unwrap_err().contains("nested deeper"));
    }
}

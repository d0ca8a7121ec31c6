//! KMZ: a ZIP archive holding one `doc.kml`, written as a stream.
//!
//! Google Earth and GDAL read a KMZ's central directory, so the archive can be written in one
//! pass without knowing the sizes up front: the local header sets general-purpose bit 3 and
//! the CRC-32 and sizes follow the compressed data in a data descriptor (APPNOTE 4.3.9).
//! Memory stays flat: the deflate stream's window and whatever the caller has not drained.
//! Archives are limited to 4 GiB (no ZIP64); a larger export is an error, not a broken file.

use flate2::write::DeflateEncoder;
use flate2::{Compression, Crc};
use std::io::{self, Write};

/// The one entry's name, as Google Earth expects it.
pub const ENTRY_NAME: &str = "doc.kml";

const LOCAL_HEADER: u32 = 0x0403_4b50;
const DATA_DESCRIPTOR: u32 = 0x0807_4b50;
const CENTRAL_HEADER: u32 = 0x0201_4b50;
const END_OF_CENTRAL: u32 = 0x0605_4b50;
/// Bit 3 (sizes in the data descriptor) and bit 11 (UTF-8 names).
const FLAGS: u16 = 0x0808;
const DEFLATE: u16 = 8;
/// ZIP 2.0: deflate.
const VERSION: u16 = 20;
/// Uncompressed bytes handed to deflate at a time.
const BLOCK: usize = 64 * 1024;

/// Writes `doc.kml` into a ZIP archive as it is produced; implements `io::Write` for the
/// uncompressed KML.
pub struct KmzWriter<W: Write> {
    enc: DeflateEncoder<W>,
    /// KML not yet compressed: deflate is called on 64 KiB blocks, not on every small
    /// write of the KML writer (which made it several times slower).
    pending: Vec<u8>,
    crc: Crc,
    /// Uncompressed bytes so far (`Crc::amount` is 32-bit and would wrap).
    size: u64,
    dos_time: u16,
    dos_date: u16,
}

/// MS-DOS time and date fields of a UTC time (2-second resolution, years 1980–2107).
pub fn dos_datetime(t: chrono::DateTime<chrono::Utc>) -> (u16, u16) {
    use chrono::{Datelike, Timelike};
    let year = t.year().clamp(1980, 2107) as u16;
    let time = ((t.hour() as u16) << 11) | ((t.minute() as u16) << 5) | (t.second() as u16 / 2);
    let date = ((year - 1980) << 9) | ((t.month() as u16) << 5) | t.day() as u16;
    (time, date)
}

impl<W: Write> KmzWriter<W> {
    /// Starts the archive: writes the entry's local header into `out`. `modified` is the
    /// entry's time stamp.
    pub fn new(mut out: W, modified: chrono::DateTime<chrono::Utc>) -> io::Result<KmzWriter<W>> {
        let (dos_time, dos_date) = dos_datetime(modified);
        let mut h = Vec::with_capacity(30 + ENTRY_NAME.len());
        h.extend_from_slice(&LOCAL_HEADER.to_le_bytes());
        h.extend_from_slice(&VERSION.to_le_bytes());
        h.extend_from_slice(&FLAGS.to_le_bytes());
        h.extend_from_slice(&DEFLATE.to_le_bytes());
        h.extend_from_slice(&dos_time.to_le_bytes());
        h.extend_from_slice(&dos_date.to_le_bytes());
        h.extend_from_slice(&[0; 12]); // CRC and sizes: in the data descriptor
        h.extend_from_slice(&(ENTRY_NAME.len() as u16).to_le_bytes());
        h.extend_from_slice(&0u16.to_le_bytes());
        h.extend_from_slice(ENTRY_NAME.as_bytes());
        out.write_all(&h)?;
        Ok(KmzWriter {
            enc: DeflateEncoder::new(out, Compression::fast()),
            pending: Vec::with_capacity(BLOCK),
            crc: Crc::new(),
            size: 0,
            dos_time,
            dos_date,
        })
    }

    /// The sink the compressed bytes go to, so a caller can drain a buffer as it fills.
    pub fn get_mut(&mut self) -> &mut W {
        self.enc.get_mut()
    }

    /// Ends the entry and writes the data descriptor and the central directory.
    pub fn finish(mut self) -> io::Result<W> {
        self.compress_pending()?;
        self.enc.try_finish()?;
        let too_big = || io::Error::other("the KMZ would pass 4 GiB; export fewer defects");
        let compressed = u32::try_from(self.enc.total_out()).map_err(|_| too_big())?;
        let uncompressed = u32::try_from(self.size).map_err(|_| too_big())?;
        let crc = self.crc.sum();
        let mut out = self.enc.finish()?;
        let mut t = Vec::with_capacity(16 + 46 + ENTRY_NAME.len() + 22);
        t.extend_from_slice(&DATA_DESCRIPTOR.to_le_bytes());
        for v in [crc, compressed, uncompressed] {
            t.extend_from_slice(&v.to_le_bytes());
        }
        let local_len = 30 + ENTRY_NAME.len() as u64;
        let central_offset =
            u32::try_from(local_len + compressed as u64 + 16).map_err(|_| too_big())?;
        let central_start = t.len();
        t.extend_from_slice(&CENTRAL_HEADER.to_le_bytes());
        t.extend_from_slice(&VERSION.to_le_bytes()); // made by
        t.extend_from_slice(&VERSION.to_le_bytes()); // needed
        t.extend_from_slice(&FLAGS.to_le_bytes());
        t.extend_from_slice(&DEFLATE.to_le_bytes());
        t.extend_from_slice(&self.dos_time.to_le_bytes());
        t.extend_from_slice(&self.dos_date.to_le_bytes());
        for v in [crc, compressed, uncompressed] {
            t.extend_from_slice(&v.to_le_bytes());
        }
        t.extend_from_slice(&(ENTRY_NAME.len() as u16).to_le_bytes());
        t.extend_from_slice(&[0; 4]); // extra and comment lengths
        t.extend_from_slice(&[0; 4]); // disk number, internal attributes
        t.extend_from_slice(&[0; 4]); // external attributes
        t.extend_from_slice(&0u32.to_le_bytes()); // the local header's offset
        t.extend_from_slice(ENTRY_NAME.as_bytes());
        let central_len = (t.len() - central_start) as u32;
        t.extend_from_slice(&END_OF_CENTRAL.to_le_bytes());
        t.extend_from_slice(&[0; 4]); // this disk, the directory's disk
        t.extend_from_slice(&1u16.to_le_bytes());
        t.extend_from_slice(&1u16.to_le_bytes());
        t.extend_from_slice(&central_len.to_le_bytes());
        t.extend_from_slice(&central_offset.to_le_bytes());
        t.extend_from_slice(&0u16.to_le_bytes());
        out.write_all(&t)?;
        Ok(out)
    }
}

impl<W: Write> KmzWriter<W> {
    fn compress_pending(&mut self) -> io::Result<()> {
        self.enc.write_all(&self.pending)?;
        self.pending.clear();
        Ok(())
    }
}

impl<W: Write> Write for KmzWriter<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.crc.update(buf);
        self.size += buf.len() as u64;
        self.pending.extend_from_slice(buf);
        if self.pending.len() >= BLOCK {
            self.compress_pending()?;
        }
        Ok(buf.len())
    }

    /// Compresses what is pending and flushes deflate's output (a sync flush: it costs
    /// ratio, so the exports never call it between rows).
    fn flush(&mut self) -> io::Result<()> {
        self.compress_pending()?;
        self.enc.flush()
    }
}

fn u16_at(b: &[u8], i: usize) -> io::Result<u16> {
    b.get(i..i + 2)
        .map(|x| u16::from_le_bytes([x[0], x[1]]))
        .ok_or_else(|| bad("truncated"))
}

fn u32_at(b: &[u8], i: usize) -> io::Result<u32> {
    b.get(i..i + 4)
        .map(|x| u32::from_le_bytes([x[0], x[1], x[2], x[3]]))
        .ok_or_else(|| bad("truncated"))
}

fn bad(why: &str) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidData,
        format!("not a pvfleet KMZ: {why}"),
    )
}

/// Reads back the `doc.kml` of an archive [`KmzWriter`] made, the way a ZIP reader does
/// (end record → central directory → local header → inflate), checking the CRC-32 and
/// both sizes. For tests and tools; it reads only single-entry archives like ours.
pub fn read_doc(zip: &[u8]) -> io::Result<Vec<u8>> {
    use std::io::Read;
    let eocd = zip.len().checked_sub(22).ok_or_else(|| bad("too short"))?;
    if u32_at(zip, eocd)? != END_OF_CENTRAL || u16_at(zip, eocd + 10)? != 1 {
        return Err(bad("no end record of one entry"));
    }
    let cd = u32_at(zip, eocd + 16)? as usize;
    if u32_at(zip, eocd + 12)? as usize != eocd.saturating_sub(cd)
        || u32_at(zip, cd)? != CENTRAL_HEADER
    {
        return Err(bad("central directory"));
    }
    let crc = u32_at(zip, cd + 16)?;
    let csize = u32_at(zip, cd + 20)? as usize;
    let size = u32_at(zip, cd + 24)? as usize;
    let name_len = u16_at(zip, cd + 28)? as usize;
    if zip.get(cd + 46..cd + 46 + name_len) != Some(ENTRY_NAME.as_bytes()) {
        return Err(bad("the entry is not doc.kml"));
    }
    let local = u32_at(zip, cd + 42)? as usize;
    if u32_at(zip, local)? != LOCAL_HEADER || u16_at(zip, local + 8)? != DEFLATE {
        return Err(bad("local header"));
    }
    let data = local + 30 + u16_at(zip, local + 26)? as usize + u16_at(zip, local + 28)? as usize;
    let desc = data + csize;
    if u32_at(zip, desc)? != DATA_DESCRIPTOR || u32_at(zip, desc + 4)? != crc {
        return Err(bad("data descriptor"));
    }
    let mut out = Vec::with_capacity(size);
    flate2::read::DeflateDecoder::new(&zip[data..desc]).read_to_end(&mut out)?;
    let mut c = Crc::new();
    c.update(&out);
    if out.len() != size || c.sum() != crc {
        return Err(bad("CRC or size mismatch"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    fn read_back(zip: &[u8]) -> Vec<u8> {
        read_doc(zip).unwrap()
    }

    #[test]
    fn an_archive_reads_back_to_the_same_kml() {
        let t = chrono::DateTime::parse_from_rfc3339("2026-12-15T10:30:08Z")
            .unwrap()
            .to_utc();
        let mut w = KmzWriter::new(Vec::new(), t).unwrap();
        let mut kml = Vec::new();
        for i in 0..20_000 {
            let line = format!("<Placemark><name>defect {i}</name></Placemark>\n");
            w.write_all(line.as_bytes()).unwrap();
            kml.extend_from_slice(line.as_bytes());
        }
        let zip = w.finish().unwrap();
        assert!(
            zip.len() < kml.len() / 4,
            "deflate compresses repetitive KML"
        );
        assert_eq!(read_back(&zip), kml);
    }

    #[test]
    fn draining_the_buffer_midway_keeps_the_archive_whole() {
        let t = chrono::DateTime::UNIX_EPOCH;
        let mut w = KmzWriter::new(Vec::new(), t).unwrap();
        let mut drained = Vec::new();
        let mut kml = Vec::new();
        for i in 0..50_000u32 {
            let line = format!("{i:08x} {}\n", i.wrapping_mul(2_654_435_761));
            w.write_all(line.as_bytes()).unwrap();
            kml.extend_from_slice(line.as_bytes());
            if w.get_mut().len() > 4096 {
                drained.append(w.get_mut());
            }
        }
        drained.extend(w.finish().unwrap());
        assert_eq!(read_back(&drained), kml);
    }

    #[test]
    fn an_empty_document_is_a_valid_archive() {
        let zip = KmzWriter::new(Vec::new(), chrono::DateTime::UNIX_EPOCH)
            .unwrap()
            .finish()
            .unwrap();
        assert!(read_back(&zip).is_empty());
    }

    #[test]
    fn a_damaged_archive_is_an_error() {
        let mut w = KmzWriter::new(Vec::new(), chrono::DateTime::UNIX_EPOCH).unwrap();
        w.write_all(b"<kml/>").unwrap();
        let mut zip = w.finish().unwrap();
        assert!(read_doc(&zip[..zip.len() - 1]).is_err(), "truncated");
        // A flipped byte in the compressed data: the inflate or the CRC-32 check fails.
        zip[30 + ENTRY_NAME.len() + 1] ^= 0x55;
        assert!(read_doc(&zip).is_err(), "corrupted");
        assert!(read_doc(b"PK").is_err());
    }

    #[test]
    fn dos_times_pack_fields() {
        let t = chrono::DateTime::parse_from_rfc3339("2026-12-15T10:30:08Z")
            .unwrap()
            .to_utc();
        let (time, date) = dos_datetime(t);
        assert_eq!(time >> 11, 10);
        assert_eq!((time >> 5) & 63, 30);
        assert_eq!(time & 31, 4);
        assert_eq!(date >> 9, 46);
        assert_eq!((date >> 5) & 15, 12);
        assert_eq!(date & 31, 15);
    }
}

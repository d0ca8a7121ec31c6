//! PostgreSQL `COPY … FROM STDIN` text format, for bulk rows inside a transaction: COPY
//! skips the per-row executor work of `INSERT … SELECT FROM UNNEST` (the ingest benchmark's
//! anchor is exactly this path).

use chrono::{DateTime, SecondsFormat, Utc};
use std::fmt::Write;

/// Builds the text of a COPY stream, one row at a time.
#[derive(Debug, Default)]
pub struct CopyText {
    buf: String,
    /// Whether the current row has a field yet (a tab goes before every later one).
    in_row: bool,
}

impl CopyText {
    /// An empty stream with room for about `bytes`.
    pub fn with_capacity(bytes: usize) -> Self {
        CopyText {
            buf: String::with_capacity(bytes),
            in_row: false,
        }
    }

    fn sep(&mut self) {
        if self.in_row {
            self.buf.push('\t');
        }
        self.in_row = true;
    }

    /// A text field, escaped (backslash, tab, newline, carriage return).
    pub fn text(&mut self, s: &str) -> &mut Self {
        self.sep();
        for c in s.chars() {
            match c {
                '\\' => self.buf.push_str("\\\\"),
                '\t' => self.buf.push_str("\\t"),
                '\n' => self.buf.push_str("\\n"),
                '\r' => self.buf.push_str("\\r"),
                c => self.buf.push(c),
            }
        }
        self
    }

    /// A nullable text field.
    pub fn opt_text(&mut self, s: Option<&str>) -> &mut Self {
        match s {
            Some(s) => self.text(s),
            None => self.null(),
        }
    }

    /// SQL NULL.
    pub fn null(&mut self) -> &mut Self {
        self.sep();
        self.buf.push_str("\\N");
        self
    }

    /// A number or anything whose `Display` needs no escaping (integers, finite floats).
    pub fn plain(&mut self, v: impl std::fmt::Display) -> &mut Self {
        self.sep();
        write!(self.buf, "{v}").expect("writing to a String");
        self
    }

    /// A nullable number.
    pub fn opt_plain(&mut self, v: Option<impl std::fmt::Display>) -> &mut Self {
        match v {
            Some(v) => self.plain(v),
            None => self.null(),
        }
    }

    /// A timestamp, RFC 3339 with microseconds (PostgreSQL's resolution).
    pub fn time(&mut self, t: DateTime<Utc>) -> &mut Self {
        self.plain(t.to_rfc3339_opts(SecondsFormat::Micros, true))
    }

    /// Ends the row.
    pub fn end_row(&mut self) {
        self.buf.push('\n');
        self.in_row = false;
    }

    /// The stream's bytes.
    pub fn as_bytes(&self) -> &[u8] {
        self.buf.as_bytes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_what_copy_text_format_reserves() {
        let mut c = CopyText::default();
        c.text("a\tb\\c\nd\re")
            .null()
            .plain(1.5)
            .opt_plain(None::<i32>);
        c.end_row();
        c.opt_text(Some("x")).plain(-3);
        c.end_row();
        assert_eq!(
            std::str::from_utf8(c.as_bytes()).unwrap(),
            "a\\tb\\\\c\\nd\\re\t\\N\t1.5\t\\N\nx\t-3\n"
        );
    }

    #[test]
    fn times_keep_microseconds_in_utc() {
        let t = DateTime::parse_from_rfc3339("2025-09-30T10:12:31.123456+02:00")
            .unwrap()
            .with_timezone(&Utc);
        let mut c = CopyText::default();
        c.time(t);
        assert_eq!(c.as_bytes(), b"2025-09-30T08:12:31.123456Z");
    }
}

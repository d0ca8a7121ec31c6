//! The sent/acked/stored/lost/doubled line each fault test checks, written to
//! `target/reliability/faults-<name>.md` for docs/RELIABILITY.md.

/// One fault's figures. `acked`: what the sender was told is safe (HTTP 2xx, a broker
/// PUBACK, an outbox push that returned Ok); `lost`: acked but never stored; `doubled`:
/// stored more than once (observations beyond one per detection sent).
pub struct Figures {
    pub fault: &'static str,
    pub sent: usize,
    pub acked: usize,
    pub stored: usize,
    pub lost: usize,
    pub doubled: usize,
    pub note: String,
}

impl Figures {
    /// Asserts the invariant (nothing acked lost, nothing doubled) and writes the row.
    pub fn check_and_write(&self, name: &str) {
        assert_eq!(self.lost, 0, "{}: acked reports were lost", self.fault);
        assert_eq!(self.doubled, 0, "{}: reports were stored twice", self.fault);
        assert!(
            self.stored >= self.acked,
            "{}: fewer stored than acked",
            self.fault
        );
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/reliability");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join(format!("faults-{name}.md")),
            format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                self.fault, self.sent, self.acked, self.stored, self.lost, self.doubled, self.note
            ),
        )
        .unwrap();
    }
}

//! A private Mosquitto per test: its own port, config and persistence directory, killed on
//! drop. Restartable on the same port with the same persistence, for broker-restart tests.

use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct Broker {
    pub port: u16,
    dir: tempfile::TempDir,
    child: Option<Child>,
    /// Extra configuration lines (authentication and ACL).
    extra: String,
}

/// The lines of `deploy/mosquitto.conf` every test broker shares: its packet limit.
const DEPLOY_LIMITS: &str = "max_packet_size 66060288\n";

/// A port nothing listens on right now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn binary() -> PathBuf {
    PathBuf::from(std::env::var("PVTEST_MOSQUITTO").expect(
        "PVTEST_MOSQUITTO is not set: run the tests through scripts/test, which provides Mosquitto",
    ))
}

impl Broker {
    pub fn start() -> Broker {
        let dir = tempfile::tempdir().unwrap();
        let mut b = Broker {
            port: free_port(),
            dir,
            child: None,
            extra: String::new(),
        };
        b.spawn();
        b
    }

    /// A broker that keeps nothing on disk: a restart loses every message it held.
    pub fn start_volatile() -> Broker {
        let dir = tempfile::tempdir().unwrap();
        let mut b = Broker {
            port: free_port(),
            dir,
            child: None,
            extra: "allow_anonymous true\npersistence false\n".into(),
        };
        b.spawn();
        b
    }

    /// A broker with `extra` configuration lines (more listeners, say), anonymous access and
    /// persistence on.
    pub fn start_with(extra: &str) -> Broker {
        let dir = tempfile::tempdir().unwrap();
        let mut b = Broker {
            port: free_port(),
            dir,
            child: None,
            extra: format!("allow_anonymous true\n{extra}"),
        };
        b.spawn();
        b
    }

    /// A broker that wants a password (`users`, written with the real `mosquitto_passwd`)
    /// and enforces the production ACL, `deploy/mosquitto.acl`.
    pub fn start_with_acl(users: &[(&str, &str)]) -> Broker {
        let dir = tempfile::tempdir().unwrap();
        let passwd = dir.path().join("passwd");
        std::fs::write(&passwd, "").unwrap();
        for (u, p) in users {
            let ok = Command::new("mosquitto_passwd")
                .arg("-b")
                .arg(&passwd)
                .arg(u)
                .arg(p)
                .status()
                .expect("mosquitto_passwd (Debian's mosquitto package) runs");
            assert!(ok.success(), "mosquitto_passwd failed for {u}");
        }
        let acl = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/mosquitto.acl");
        let extra = format!(
            "allow_anonymous false\npassword_file {}\nacl_file {}\n",
            passwd.display(),
            acl.display()
        );
        let mut b = Broker {
            port: free_port(),
            dir,
            child: None,
            extra,
        };
        b.spawn();
        b
    }

    /// A broker with a second, TLS listener (`tls_port`) whose certificate for 127.0.0.1 is
    /// signed by a CA made here with the real `openssl`; returns the broker, the TLS port
    /// and the CA's PEM.
    pub fn start_with_tls() -> (Broker, u16, Vec<u8>) {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let openssl = |args: &[&str]| {
            let out = Command::new("openssl")
                .args(args)
                .current_dir(d)
                .output()
                .expect("openssl (Debian's openssl package) runs");
            assert!(
                out.status.success(),
                "openssl {args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        openssl(&[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "2",
            "-subj",
            "/CN=pvfleet test CA",
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
        ]);
        openssl(&[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-subj",
            "/CN=127.0.0.1",
            "-keyout",
            "server.key",
            "-out",
            "server.csr",
        ]);
        std::fs::write(
            d.join("san.ext"),
            "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n",
        )
        .unwrap();
        openssl(&[
            "x509",
            "-req",
            "-in",
            "server.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "san.ext",
            "-out",
            "server.pem",
        ]);
        let tls_port = free_port();
        let extra = format!(
            "allow_anonymous true\npersistence true\nlistener {tls_port} 127.0.0.1\ncafile {0}/ca.pem\ncertfile {0}/server.pem\nkeyfile {0}/server.key\n",
            d.display()
        );
        let ca = std::fs::read(d.join("ca.pem")).unwrap();
        let mut b = Broker {
            port: free_port(),
            dir,
            child: None,
            extra,
        };
        b.spawn();
        let deadline = Instant::now() + Duration::from_secs(10);
        while TcpStream::connect(("127.0.0.1", tls_port)).is_err() {
            assert!(Instant::now() < deadline, "no TLS listener on {tls_port}");
            std::thread::sleep(Duration::from_millis(20));
        }
        (b, tls_port, ca)
    }

    fn spawn(&mut self) {
        let conf = self.dir.path().join("mosquitto.conf");
        std::fs::write(
            &conf,
            format!(
                "listener {} 127.0.0.1\n{}persistence_location {}/\nuser root\nmax_queued_messages 100000\n{}",
                self.port,
                if self.extra.is_empty() {
                    "allow_anonymous true\npersistence true\n".to_string()
                } else if self.extra.contains("persistence") {
                    self.extra.clone()
                } else {
                    format!("{}persistence true\n", self.extra)
                },
                self.dir.path().display(),
                // The production packet limit (deploy/mosquitto.conf).
                DEPLOY_LIMITS,
            ),
        )
        .unwrap();
        let child = Command::new(binary())
            .arg("-c")
            .arg(&conf)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("mosquitto starts");
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(10);
        while TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(
                Instant::now() < deadline,
                "mosquitto did not listen on {}",
                self.port
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Removes `user` from the password file of a [`Broker::start_with_acl`] broker and
    /// has the broker reload it (SIGHUP): new connections of that user are refused.
    pub fn remove_user(&self, user: &str) {
        let ok = Command::new("mosquitto_passwd")
            .arg("-D")
            .arg(self.dir.path().join("passwd"))
            .arg(user)
            .status()
            .expect("mosquitto_passwd runs");
        assert!(ok.success(), "mosquitto_passwd -D {user} failed");
        let pid = self.child.as_ref().expect("the broker runs").id();
        let _ = Command::new("kill")
            .arg("-HUP")
            .arg(pid.to_string())
            .status();
        // The reload is asynchronous; give it a moment.
        std::thread::sleep(Duration::from_millis(300));
    }

    pub fn url(&self) -> String {
        format!("mqtt://127.0.0.1:{}", self.port)
    }

    /// Stops the broker gracefully (it writes its persistence) and starts it again.
    pub fn restart(&mut self) {
        self.stop();
        self.spawn();
    }

    /// Kills the broker with SIGKILL (no chance to save its persistence) and starts it
    /// again on the same port.
    pub fn kill_and_restart(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        self.spawn();
    }

    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            sigterm(c.id());
            let deadline = Instant::now() + Duration::from_secs(5);
            while c.try_wait().unwrap().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn sigterm(pid: u32) {
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(pid.to_string())
        .status();
}

impl Drop for Broker {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

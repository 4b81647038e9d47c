//! Which link the device has right now, and noticing when that changes (a dock event).
//!
//! The link comes from one of three sources ([`LinkSource`]):
//!
//! - fixed, from the config or `--link NAME`;
//! - a **link-state file** that the vessel's router (or a script) rewrites, `--link-file PATH`;
//! - a **link-state endpoint** answering `GET` with the same text, `--link-url URL`.
//!
//! The text is either a bare profile name (`ethernet`, `vdes-ter`, …) or `down`, or a small
//! TOML document:
//!
//! ```toml
//! link = "vdes-ter"        # a profile name, or "down"
//! rate_bps = 153600        # optional: overrides the profile's nominal rate (e.g. a 50 kHz channel)
//! ```
//!
//! [`LinkWatcher`] re-reads the source at most every `poll` and reports a change, so a running
//! `eds sync --watch` moves from VDES to Ethernet when the robot docks. A source that cannot be
//! read (file missing, endpoint down) reads as `down`, with the reason kept for the status.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::Deserialize;

/// Where the current link is read from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkSource {
    /// Always this link (a profile name, or `down`).
    Fixed(String),
    /// A file whose content names the link.
    File(PathBuf),
    /// An HTTP endpoint whose `GET` answer names the link.
    Endpoint(String),
}

/// The link as last read.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkReading {
    /// Profile name; `None` when the link is down.
    pub profile: Option<String>,
    /// Nominal rate override in bits/s.
    pub rate_bps: Option<u64>,
    /// Why the link reads as down, when the source could not be read or parsed.
    pub problem: Option<String>,
}

impl LinkReading {
    /// A link that is down for `reason`.
    pub fn down(reason: impl Into<String>) -> Self {
        LinkReading {
            profile: None,
            rate_bps: None,
            problem: Some(reason.into()),
        }
    }

    /// Whether any link is up.
    pub fn is_up(&self) -> bool {
        self.profile.is_some()
    }

    /// A short human description: `vdes-ter`, `vdes-ter @ 153600 bps`, `down (reason)`.
    pub fn describe(&self) -> String {
        match (&self.profile, self.rate_bps, &self.problem) {
            (Some(p), Some(r), _) => format!("{p} @ {r} bps"),
            (Some(p), None, _) => p.clone(),
            (None, _, Some(why)) => format!("down ({why})"),
            (None, _, None) => "down".into(),
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LinkDoc {
    link: String,
    #[serde(default)]
    rate_bps: Option<u64>,
}

/// Parses the text of a link-state file or endpoint. `what` names the source in errors.
pub fn parse_link_text(text: &str, what: &str) -> Result<LinkReading, String> {
    let trimmed = text.trim();
    let word_ok = |w: &str| {
        !w.is_empty()
            && w.len() <= 64
            && w.bytes()
                .all(|c| c.is_ascii_alphanumeric() || c == b'-' || c == b'_')
    };
    let (name, rate_bps) = if word_ok(trimmed) {
        (trimmed.to_owned(), None)
    } else {
        let doc: LinkDoc = toml::from_str(trimmed)
            .map_err(|e| format!("{what}: neither a link name nor TOML `link = \"NAME\"`: {e}"))?;
        if !word_ok(doc.link.trim()) {
            return Err(format!("{what}: link {:?} is not a profile name", doc.link));
        }
        if doc.rate_bps == Some(0) {
            return Err(format!("{what}: rate_bps must be above 0"));
        }
        (doc.link.trim().to_owned(), doc.rate_bps)
    };
    if matches!(name.as_str(), "down" | "none" | "offline") {
        return Ok(LinkReading {
            profile: None,
            rate_bps: None,
            problem: None,
        });
    }
    Ok(LinkReading {
        profile: Some(name),
        rate_bps,
        problem: None,
    })
}

impl LinkSource {
    /// Reads the source now. Never fails: an unreadable source reads as down, with the reason.
    pub fn read(&self) -> LinkReading {
        match self {
            LinkSource::Fixed(name) => {
                parse_link_text(name, "--link").unwrap_or_else(LinkReading::down)
            }
            LinkSource::File(path) => match std::fs::read_to_string(path) {
                Ok(text) => parse_link_text(&text, &format!("link-state file {}", path.display()))
                    .unwrap_or_else(LinkReading::down),
                Err(e) => LinkReading::down(format!(
                    "link-state file {} unreadable: {e}",
                    path.display()
                )),
            },
            LinkSource::Endpoint(url) => {
                let agent = ureq::AgentBuilder::new()
                    .timeout(Duration::from_secs(2))
                    .build();
                match agent.get(url).call() {
                    Ok(resp) => match resp.into_string() {
                        Ok(text) => parse_link_text(&text, &format!("link-state endpoint {url}"))
                            .unwrap_or_else(LinkReading::down),
                        Err(e) => LinkReading::down(format!("link-state endpoint {url}: {e}")),
                    },
                    Err(e) => LinkReading::down(format!("link-state endpoint {url}: {e}")),
                }
            }
        }
    }

    /// A short description of the source, for the status.
    pub fn describe(&self) -> String {
        match self {
            LinkSource::Fixed(n) => format!("fixed {n}"),
            LinkSource::File(p) => format!("file {}", p.display()),
            LinkSource::Endpoint(u) => format!("endpoint {u}"),
        }
    }
}

/// Re-reads a [`LinkSource`] at most every `poll` and reports changes.
#[derive(Debug)]
pub struct LinkWatcher {
    source: LinkSource,
    poll: Duration,
    last_read: Option<Instant>,
    current: LinkReading,
}

impl LinkWatcher {
    /// Reads the source once now.
    pub fn new(source: LinkSource, poll: Duration) -> Self {
        let current = source.read();
        LinkWatcher {
            source,
            poll,
            last_read: Some(Instant::now()),
            current,
        }
    }

    /// The link as last read.
    pub fn current(&self) -> &LinkReading {
        &self.current
    }

    /// The source.
    pub fn source(&self) -> &LinkSource {
        &self.source
    }

    /// Re-reads the source if `poll` has passed; returns the new reading when it differs.
    pub fn poll(&mut self) -> Option<&LinkReading> {
        if self.last_read.is_some_and(|t| t.elapsed() < self.poll) {
            return None;
        }
        self.last_read = Some(Instant::now());
        let next = self.source.read();
        if next == self.current {
            return None;
        }
        self.current = next;
        Some(&self.current)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bare_names_toml_and_down() {
        let r = parse_link_text("vdes-ter\n", "t").unwrap();
        assert_eq!(r.profile.as_deref(), Some("vdes-ter"));
        assert_eq!(r.rate_bps, None);
        let r = parse_link_text("link = \"vdes-ter\"\nrate_bps = 153600\n", "t").unwrap();
        assert_eq!(
            (r.profile.as_deref(), r.rate_bps),
            (Some("vdes-ter"), Some(153_600))
        );
        assert!(!parse_link_text("down", "t").unwrap().is_up());
        assert!(!parse_link_text("link = \"none\"", "t").unwrap().is_up());
    }

    #[test]
    fn bad_text_names_the_source() {
        let e = parse_link_text("link = 5", "link-state file /x").unwrap_err();
        assert!(e.contains("link-state file /x"), "{e}");
        let e = parse_link_text("link = \"a b\"", "f").unwrap_err();
        assert!(e.contains("not a profile name"), "{e}");
        let e = parse_link_text("link = \"eth\"\nrate_bps = 0", "f").unwrap_err();
        assert!(e.contains("rate_bps"), "{e}");
        let e = parse_link_text("link = \"eth\"\nspeed = 1", "f").unwrap_err();
        assert!(e.contains("speed"), "{e}");
    }

    #[test]
    fn a_missing_file_reads_as_down_and_a_change_is_seen() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("link");
        let mut w = LinkWatcher::new(LinkSource::File(path.clone()), Duration::ZERO);
        assert!(!w.current().is_up());
        assert!(w
            .current()
            .problem
            .as_deref()
            .unwrap()
            .contains("unreadable"));
        std::fs::write(&path, "vdes-ter").unwrap();
        assert_eq!(
            w.poll().and_then(|r| r.profile.clone()).as_deref(),
            Some("vdes-ter")
        );
        assert!(w.poll().is_none(), "no change, no report");
        std::fs::write(&path, "ethernet").unwrap();
        assert_eq!(w.poll().unwrap().describe(), "ethernet");
    }
}

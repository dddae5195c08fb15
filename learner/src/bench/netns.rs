//! A network namespace joined to this one by a veth pair: a second "host"
//! on one machine, for the remote-actor test and the Zenoh benchmark.
//! Creating one needs root and iproute2; both sides are removed on drop.

use std::net::Ipv4Addr;
use std::process::Command;

/// The namespace `name`, reachable at `peer_ip` from here and reaching this
/// side at `host_ip`.
pub struct Netns {
    /// The namespace's name (`ip netns exec NAME ...`).
    pub name: String,
    /// This side's end of the veth pair.
    pub host_if: String,
    /// This side's address on the pair.
    pub host_ip: Ipv4Addr,
    /// The namespace's address on the pair.
    pub peer_ip: Ipv4Addr,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// A third octet `X` of `10.213.X.0/24` that no interface of this host uses
/// yet, starting from one derived from `pid` (two namespaces made at once
/// by different processes rarely meet; an address in use never is taken).
fn free_subnet(pid: u32) -> Result<u8, String> {
    let out = Command::new("ip")
        .args(["-o", "-4", "addr", "show"])
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let used: Vec<u8> = text
        .split_whitespace()
        .filter_map(|w| w.strip_prefix("10.213."))
        .filter_map(|rest| rest.split('.').next()?.parse().ok())
        .collect();
    (0..250u32)
        .map(|k| ((pid + k) % 250 + 1) as u8)
        .find(|x| !used.contains(x))
        .ok_or_else(|| "every subnet of 10.213.0.0/16 is in use".to_string())
}

impl Netns {
    /// A fresh namespace named after `tag` and this process, with a /24 of
    /// `10.213.0.0/16` of its own; the error says why it cannot be made.
    /// `tag` tells apart the namespaces of one process (4 characters count).
    pub fn create(tag: &str) -> Result<Self, String> {
        let pid = std::process::id();
        let subnet = free_subnet(pid)?;
        let id = format!("{}{}", &tag[..tag.len().min(4)], pid % 100_000);
        let ns = Netns {
            name: format!("fam-{tag}-{pid}"),
            host_if: format!("h{id}"),
            host_ip: Ipv4Addr::new(10, 213, subnet, 1),
            peer_ip: Ipv4Addr::new(10, 213, subnet, 2),
        };
        let peer_if = format!("n{id}");
        ip(&["netns", "add", &ns.name])?;
        // From here on, drop removes whatever was made.
        let host_cidr = format!("{}/24", ns.host_ip);
        let peer_cidr = format!("{}/24", ns.peer_ip);
        ip(&[
            "link",
            "add",
            &ns.host_if,
            "type",
            "veth",
            "peer",
            "name",
            &peer_if,
        ])?;
        ip(&["link", "set", &peer_if, "netns", &ns.name])?;
        ip(&["addr", "add", &host_cidr, "dev", &ns.host_if])?;
        ip(&["link", "set", &ns.host_if, "up"])?;
        let inside = |args: &[&str]| {
            let mut all = vec!["netns", "exec", ns.name.as_str(), "ip"];
            all.extend_from_slice(args);
            ip(&all)
        };
        inside(&["addr", "add", &peer_cidr, "dev", &peer_if])?;
        inside(&["link", "set", &peer_if, "up"])?;
        inside(&["link", "set", "lo", "up"])?;
        Ok(ns)
    }

    /// Brings this side of the link down (a cut cable) or up again.
    pub fn set_link(&self, up: bool) -> Result<(), String> {
        ip(&["link", "set", &self.host_if, if up { "up" } else { "down" }])
    }

    /// `program` run inside the namespace.
    pub fn command(&self, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.name]).arg(program);
        c
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = ip(&["link", "del", &self.host_if]);
        let _ = ip(&["netns", "del", &self.name]);
    }
}

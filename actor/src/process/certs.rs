//! The run's certificate authority and the hosts' certificates for Zenoh
//! over TLS with mutual authentication (feature `zenoh`).
//!
//! The learner's host holds the CA (`learner certs init`). An actor host
//! makes its own key and a signing request (`actor certs request`); the
//! learner's host signs the request (`learner certs sign`) and sends back
//! the certificate with `ca.pem`. Only public material crosses hosts: the
//! private keys never leave the host that made them.
//!
//! A certificate folder holds, by role:
//! - the learner's host: `ca.pem`, `ca-key.pem`, `learner.pem`, `learner-key.pem`;
//! - an actor host: `ca.pem`, `actor.pem`, `actor-key.pem` (and `actor.csr`).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use rcgen::{
    BasicConstraints, CertificateParams, CertificateSigningRequestParams, DnType, ExtendedKeyUsagePurpose,
    IsCa, Issuer, KeyPair, KeyUsagePurpose,
};

/// How long the certificates made here stay valid.
const VALID_DAYS: i64 = 365;

/// The three files one side of a TLS link presents and trusts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The run's CA certificate: the only issuer the other side may have.
    pub ca: PathBuf,
    /// This host's certificate, signed by the CA.
    pub cert: PathBuf,
    /// This host's private key.
    pub key: PathBuf,
}

impl TlsFiles {
    /// The learner's files in `dir` (`learner certs init`).
    pub fn learner(dir: &Path) -> Self {
        Self {
            ca: dir.join("ca.pem"),
            cert: dir.join("learner.pem"),
            key: dir.join("learner-key.pem"),
        }
    }

    /// An actor host's files in `dir` (`actor certs request`, then the
    /// signed `actor.pem` and `ca.pem` from the learner's host).
    pub fn actor(dir: &Path) -> Self {
        Self {
            ca: dir.join("ca.pem"),
            cert: dir.join("actor.pem"),
            key: dir.join("actor-key.pem"),
        }
    }

    /// Every file is there, or an error names the first missing one and
    /// the command that makes it.
    pub fn check(&self, how: &str) -> anyhow::Result<()> {
        for path in [&self.ca, &self.cert, &self.key] {
            if !path.is_file() {
                bail!("{} is missing: {how}", path.display());
            }
        }
        Ok(())
    }
}

/// Writes `text` to a new file; a private key readable by its owner only.
fn write_new(path: &Path, text: &str, private: bool) -> anyhow::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(if private { 0o600 } else { 0o644 })
        .open(path)
        .with_context(|| {
            format!(
                "cannot create {} (an existing file is never overwritten)",
                path.display()
            )
        })?;
    file.write_all(text.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

fn read(path: &Path) -> anyhow::Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
}

/// From now for [`VALID_DAYS`].
fn validity(params: &mut CertificateParams) {
    let now = time::OffsetDateTime::now_utc();
    params.not_before = now - time::Duration::minutes(5);
    params.not_after = now + time::Duration::days(VALID_DAYS);
}

/// A leaf certificate's parameters: `name` as its common name, usable for
/// `purpose`, not a CA.
fn leaf_params(
    name: &str,
    alt_names: Vec<String>,
    purpose: ExtendedKeyUsagePurpose,
) -> anyhow::Result<CertificateParams> {
    let mut params = CertificateParams::new(alt_names).context("a host name or address")?;
    params.distinguished_name.push(DnType::CommonName, name);
    params.is_ca = IsCa::ExplicitNoCa;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = vec![purpose];
    params.use_authority_key_identifier_extension = true;
    validity(&mut params);
    Ok(params)
}

/// Creates a run CA in `dir` and the learner's certificate for `hosts` (the
/// names or addresses actors connect to). Refuses to overwrite anything.
pub fn init(dir: &Path, hosts: &[String]) -> anyhow::Result<()> {
    anyhow::ensure!(
        !hosts.is_empty(),
        "name at least one --host: the address or name actor hosts connect to"
    );
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut ca_params = CertificateParams::new(Vec::<String>::new())?;
    let id: u64 = rand::random();
    ca_params
        .distinguished_name
        .push(DnType::CommonName, format!("fam-hgnn run CA {id:016x}"));
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    validity(&mut ca_params);
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca_params.self_signed(&ca_key)?;
    let issuer = Issuer::new(ca_params, ca_key);

    let learner_key = KeyPair::generate()?;
    let learner_cert = leaf_params(
        "fam-hgnn learner",
        hosts.to_vec(),
        ExtendedKeyUsagePurpose::ServerAuth,
    )?
    .signed_by(&learner_key, &issuer)?;

    let files = TlsFiles::learner(dir);
    write_new(&dir.join("ca-key.pem"), &issuer.key().serialize_pem(), true)?;
    write_new(&files.ca, &ca_cert.pem(), false)?;
    write_new(&files.key, &learner_key.serialize_pem(), true)?;
    write_new(&files.cert, &learner_cert.pem(), false)?;
    Ok(())
}

/// Creates an actor host's key and signing request in `dir`; returns the
/// request's path, the file to send to the learner's host.
pub fn request(dir: &Path, name: &str) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let key = KeyPair::generate()?;
    let mut params = CertificateParams::new(Vec::<String>::new())?;
    params.distinguished_name.push(DnType::CommonName, name);
    let csr = params.serialize_request(&key)?;
    let files = TlsFiles::actor(dir);
    let csr_path = dir.join("actor.csr");
    write_new(&files.key, &key.serialize_pem(), true)?;
    write_new(&csr_path, &csr.pem()?, false)?;
    Ok(csr_path)
}

/// Signs the actor host's request `csr` with the CA in `ca_dir` and writes
/// the certificate to `out`; returns the host's name. Only the request's
/// public key and name are taken: the certificate is a client's, never a
/// CA, whatever the request asks for.
pub fn sign(ca_dir: &Path, csr: &Path, out: &Path) -> anyhow::Result<String> {
    let request = CertificateSigningRequestParams::from_pem(&read(csr)?)
        .with_context(|| format!("{} is no valid signing request", csr.display()))?;
    let name = request
        .params
        .distinguished_name
        .get(&DnType::CommonName)
        .map(|v| match v {
            rcgen::DnValue::Utf8String(s) => s.clone(),
            other => format!("{other:?}"),
        })
        .unwrap_or_else(|| "fam-hgnn actor".to_string());
    let ca_key = KeyPair::from_pem(&read(&ca_dir.join("ca-key.pem"))?).context("the CA's key")?;
    let issuer =
        Issuer::from_ca_cert_pem(&read(&ca_dir.join("ca.pem"))?, ca_key).context("the CA's certificate")?;
    let cert = leaf_params(&name, Vec::new(), ExtendedKeyUsagePurpose::ClientAuth)?
        .signed_by(&request.public_key, &issuer)?;
    write_new(out, &cert.pem(), false)?;
    Ok(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_request_and_sign_make_a_full_set_of_each_role() {
        let root = std::env::temp_dir().join(format!("fam-hgnn-certs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let (ca_dir, actor_dir) = (root.join("learner"), root.join("actor"));
        init(&ca_dir, &["10.0.0.1".into(), "learner.lab".into()]).unwrap();
        TlsFiles::learner(&ca_dir).check("").unwrap();
        let csr = request(&actor_dir, "host-b").unwrap();
        assert!(TlsFiles::actor(&actor_dir).check("").is_err(), "not signed yet");
        let name = sign(&ca_dir, &csr, &actor_dir.join("actor.pem")).unwrap();
        assert_eq!(name, "host-b");
        std::fs::copy(ca_dir.join("ca.pem"), actor_dir.join("ca.pem")).unwrap();
        TlsFiles::actor(&actor_dir).check("").unwrap();
        // Keys are the owner's alone, and nothing is overwritten.
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(actor_dir.join("actor-key.pem"))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600);
        let again = init(&ca_dir, &["10.0.0.1".into()]).unwrap_err();
        assert!(format!("{again:#}").contains("never overwritten"), "{again:#}");
        let missing = TlsFiles::learner(&actor_dir)
            .check("run `learner certs init`")
            .unwrap_err();
        assert!(
            missing.to_string().contains("learner.pem is missing"),
            "{missing}"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_request_that_asks_to_be_a_ca_gets_a_client_certificate() {
        let root = std::env::temp_dir().join(format!("fam-hgnn-certs-ca-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        init(&root, &["10.0.0.1".into()]).unwrap();
        let key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name.push(DnType::CommonName, "sneaky");
        std::fs::write(
            root.join("x.csr"),
            params.serialize_request(&key).unwrap().pem().unwrap(),
        )
        .unwrap();
        sign(&root, &root.join("x.csr"), &root.join("x.pem")).unwrap();
        let pem = std::fs::read(root.join("x.pem")).unwrap();
        let (_, pem) = x509_parser::pem::parse_x509_pem(&pem).unwrap();
        let issued = pem.parse_x509().unwrap();
        let constraints = issued.basic_constraints().unwrap().expect("basic constraints");
        assert!(!constraints.value.ca, "a CA certificate was issued");
        let usage = issued
            .extended_key_usage()
            .unwrap()
            .expect("extended key usage")
            .value;
        assert!(usage.client_auth && !usage.server_auth);
        std::fs::remove_dir_all(&root).unwrap();
    }
}

//! Who can reach the services (README.md, "Who can reach the services").
//!
//! iceoryx2 0.10, built without its `dev_permissions` feature as here, creates every file of a
//! service for the creating process's user alone, whatever the umask (it sets the modes
//! explicitly): shared memory in `/dev/shm` 0600, static service configs 0400, event sockets 0600,
//! its folders under the root path (`/tmp/iceoryx2`) 0750. A process of another user (root
//! excepted) can neither open the service, nor register a publisher in its dynamic config, nor
//! wake its listeners. What it could do is own the files first: create the root folder, or write
//! into one that is not ours, and so hand us a service it controls. [`check`] refuses that when a
//! service is opened ([`super::open_pubsub`], [`super::open_event`]), before any frame is read.

use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use iceoryx2::prelude::{Config, PortFactory, SemanticString};

/// Where iceoryx2 keeps POSIX shared memory on Linux.
const SHM_DIR: &str = "/dev/shm";

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// The folders every service of `config` lives in: the root path, its services and nodes
/// folders.
pub fn folders(config: &Config) -> Vec<PathBuf> {
    let g = &config.global;
    [
        g.root_path().as_bytes(),
        g.service_dir().as_bytes(),
        g.node_dir().as_bytes(),
    ]
    .iter()
    .map(|b| PathBuf::from(text(b)))
    .collect()
}

/// The files that define a service: its static config (under the root path) and its dynamic
/// config (in `/dev/shm`, which holds the list of its ports). The dynamic config is named after
/// the service's unique id, which is random per creation, so it is looked up by that id.
pub fn service_files<F: PortFactory>(config: &Config, service: &F) -> anyhow::Result<Vec<PathBuf>> {
    let g = &config.global;
    let prefix = text(g.prefix.as_bytes());
    let mut static_config = PathBuf::from(text(g.service_dir().as_bytes()));
    static_config.push(format!(
        "{prefix}{}{}",
        service.service_hash().as_str(),
        text(g.service.static_config_storage_suffix.as_bytes())
    ));
    let mut files = vec![static_config];
    if cfg!(target_os = "linux") {
        // `<prefix><hash of the config's type>_<unique service id><suffix>`
        let tail = format!(
            "_{}{}",
            service.unique_service_id().value(),
            text(g.service.dynamic_config_storage_suffix.as_bytes())
        );
        let dynamic = std::fs::read_dir(SHM_DIR)
            .map_err(|e| anyhow::anyhow!("listing {SHM_DIR}: {e}"))?
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .find(|n| n.starts_with(&prefix) && n.ends_with(&tail))
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "the dynamic config of service {:?} ({prefix}…{tail}) is not in {SHM_DIR}",
                    service.name().as_str()
                )
            })?;
        files.push(Path::new(SHM_DIR).join(dynamic));
    }
    Ok(files)
}

/// The effective user id of this process.
pub fn effective_uid() -> u32 {
    extern "C" {
        fn geteuid() -> u32;
    }
    // SAFETY: a libc call without arguments that cannot fail.
    unsafe { geteuid() }
}

/// Refuses a file or folder that a user other than `uid` (or root) owns or that group or others
/// may write.
pub fn check_path(path: &Path, uid: u32) -> anyhow::Result<()> {
    let m =
        std::fs::metadata(path).map_err(|e| anyhow::anyhow!("checking {}: {e}", path.display()))?;
    let (owner, mode) = (m.uid(), m.mode() & 0o7777);
    if owner != uid && owner != 0 {
        anyhow::bail!(
            "{} belongs to uid {owner}, not to this process's user (uid {uid}) or root",
            path.display()
        );
    }
    if mode & 0o022 != 0 {
        anyhow::bail!(
            "{} is writable by {} (mode {mode:04o})",
            path.display(),
            if mode & 0o002 != 0 {
                "anyone"
            } else {
                "its group"
            }
        );
    }
    Ok(())
}

/// Checks that only this process's user (or root) can change `service`: its folders and the
/// files that define it ([`folders`], [`service_files`]). Called when a service is opened; a
/// service that fails is not used, since another user could publish into it or read from it.
pub fn check<F: PortFactory>(node_config: &Config, service: &F) -> anyhow::Result<()> {
    let uid = effective_uid();
    let paths = folders(node_config)
        .into_iter()
        .chain(service_files(node_config, service)?);
    for p in paths {
        check_path(&p, uid).map_err(|e| {
            anyhow::anyhow!(
                "service {:?} is not private to this user, another one could publish into it: \
                 {e} (README.md, \"Who can reach the services\")",
                service.name().as_str()
            )
        })?;
    }
    Ok(())
}

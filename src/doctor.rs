//! `raul doctor`: are the external tools there, in the right version, and can we write?

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::tools::{colmap_version_number, Tool, COLMAP_VERSION, INSTALL_HINT};

#[derive(Debug, Serialize)]
pub struct ToolReport {
    pub tool: Tool,
    pub path: Option<PathBuf>,
    pub version: Option<String>,
    /// A problem that does not stop RAUL (e.g. another COLMAP version).
    pub warning: Option<String>,
    /// A problem that does.
    pub error: Option<String>,
}

#[derive(Debug, Serialize)]
pub struct DoctorReport {
    pub tools: Vec<ToolReport>,
    pub workspace: PathBuf,
    pub workspace_writable: bool,
    pub workspace_error: Option<String>,
    /// Trained weights: XFeat's (needed only with `[features] extractor = "xfeat"`).
    pub models: Vec<ModelReport>,
    /// The command that installs what is missing, if anything is.
    pub install: Option<String>,
    pub ok: bool,
}

#[derive(Debug, Serialize)]
pub struct ModelReport {
    pub model: &'static str,
    pub path: PathBuf,
    /// The file is there and is the pinned one (sha256).
    pub ok: bool,
    /// Whether the checked config uses it (a problem then stops RAUL).
    pub needed: bool,
    /// Whether this build can run it (XFeat: the `xfeat` cargo feature).
    pub built: bool,
    pub error: Option<String>,
}

/// XFeat's weights where RAUL looks for them.
pub fn check_xfeat_weights(needed: bool) -> ModelReport {
    let path = crate::features::xfeat::default_weights_path();
    let error = crate::features::models::verify_xfeat_weights(&path)
        .err()
        .map(|e| e.to_string());
    ModelReport {
        model: "xfeat",
        ok: error.is_none(),
        path,
        needed,
        built: crate::features::xfeat::BUILT,
        error,
    }
}

/// The tools, the workspace, and XFeat's weights (`xfeat_needed`: the config extracts with it).
pub fn check(workspace: &Path, xfeat_needed: bool) -> DoctorReport {
    let mut tools = Vec::new();
    for tool in Tool::ALL {
        let mut r = ToolReport {
            tool,
            path: tool.locate(),
            version: None,
            warning: None,
            error: None,
        };
        if r.path.is_none() {
            r.error = Some(match tool.override_setting() {
                Some(o) => format!(
                    "{o} is not an executable program (unset it to use {} from PATH)",
                    tool.program()
                ),
                None => format!(
                    "{} is not installed (apt-get install -y {})",
                    tool.program(),
                    tool.package()
                ),
            });
        } else {
            match tool.version() {
                Ok(v) => {
                    if tool == Tool::Colmap {
                        match colmap_version_number(&v) {
                            Some(n) if n == COLMAP_VERSION => {}
                            Some(n) => {
                                r.warning = Some(format!(
                                    "COLMAP {n} found; RAUL is written against {COLMAP_VERSION} (Debian bookworm). It may work, but is not tested."
                                ))
                            }
                            // Not COLMAP, or a broken one: RAUL is not ready.
                            None => r.error = Some(format!(
                                "could not read COLMAP's version from {} (it printed {v:?} for `colmap help`); is it COLMAP?",
                                r.path.as_ref().map(|p| p.display().to_string()).unwrap_or_default()
                            )),
                        }
                    }
                    r.version = Some(v);
                }
                Err(e) => r.error = Some(format!("{} does not run: {e}", tool.program())),
            }
        }
        tools.push(r);
    }
    let (workspace_writable, workspace_error) = match probe_writable(workspace) {
        Ok(()) => (true, None),
        Err(e) => (false, Some(e)),
    };
    let missing = tools.iter().any(|t| t.path.is_none());
    let models = vec![check_xfeat_weights(xfeat_needed)];
    let ok = tools.iter().all(|t| t.error.is_none())
        && workspace_writable
        && models.iter().all(|m| m.ok || !m.needed);
    DoctorReport {
        tools,
        models,
        workspace: workspace.to_path_buf(),
        workspace_writable,
        workspace_error,
        install: missing.then(|| INSTALL_HINT.to_string()),
        ok,
    }
}

/// Create the folder if needed and write, then remove, a file in it.
fn probe_writable(dir: &Path) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let p = dir.join(format!(".raul-doctor-{}", std::process::id()));
    std::fs::write(&p, b"ok").map_err(|e| format!("cannot write in {}: {e}", dir.display()))?;
    let _ = std::fs::remove_file(&p);
    Ok(())
}

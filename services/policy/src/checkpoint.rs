//! Checkpoints: `policy.safetensors` (tensor names are the `vb.pp` paths, stored as f16
//! so that a full model stays small enough to commit; loaded back as f32) with a
//! `config.json` beside it holding the [`PolicyConfig`] and how it was trained. The
//! checkpoints the benchmarks use live in `models/policy/<benchmark>-<variant>/`.

use std::path::{Path, PathBuf};

use candle::Device;
use candle_nn::{VarBuilder, VarMap};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::model::{Policy, PolicyConfig, Without};

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("checkpoint {path}: config.json: {message}")]
    Config { path: PathBuf, message: String },
    #[error("checkpoint {path}: weights do not fit the config: {message}")]
    Weights { path: PathBuf, message: String },
}

/// A loaded policy, its variables and where they came from. The policy is for
/// inference: it is built over detached views of `vars` (the same storage) and compacted
/// ([`Policy::compact`]); train `vars` through a network of its own.
pub struct Checkpoint {
    pub policy: Policy,
    pub vars: VarMap,
    pub dir: PathBuf,
    /// SHA-256 of `policy.safetensors`, hex.
    pub sha256: String,
    /// `config.json`'s `training` object (how the weights were made).
    pub training: Value,
}

/// Where the committed checkpoints are: `$SAGENAV_MODELS`; else the first `models/`
/// holding a `policy/` directory in the working directory or above it, then beside the
/// executable or above it; else `models/` of the checkout this crate was built in. A
/// binary copied elsewhere, or whose checkout is gone, still finds the `models/` of the
/// checkout it is run from.
pub fn models_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("SAGENAV_MODELS") {
        return PathBuf::from(dir);
    }
    let cwd = std::env::current_dir().ok();
    let exe = std::env::current_exe().ok();
    let found = [cwd.as_deref(), exe.as_deref().and_then(Path::parent)]
        .into_iter()
        .flatten()
        .flat_map(Path::ancestors)
        .map(|d| d.join("models"))
        .find(|m| m.join("policy").is_dir());
    found.unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).ancestors().nth(2).expect("services/policy is two levels down").join("models"))
}

/// Where a variant's checkpoint lives: `models/policy/<benchmark>[-zeroshot]-<tag>`.
/// Every variant but `unseen` (a planner switch) has its own ([`Without::own_checkpoint`]):
/// without H-GP the network is trained on the target's embedding in place of waypoints,
/// as the paper trains each of its Table IV rows.
pub fn default_dir(benchmark: &str, without: Without, zero_shot: bool) -> PathBuf {
    dir_in(&models_dir().join("policy"), benchmark, without, zero_shot)
}

/// A variant's checkpoint in a directory laid out as `models/policy/` is:
/// `<root>/<benchmark>[-zeroshot]-<tag>`.
pub fn dir_in(root: &Path, benchmark: &str, without: Without, zero_shot: bool) -> PathBuf {
    let net = Without { unseen: false, ..without };
    let split = if zero_shot { "-zeroshot" } else { "" };
    root.join(format!("{benchmark}{split}-{}", net.tag()))
}

/// Writes `policy.safetensors` and `config.json` into `dir`.
pub fn save(dir: &Path, config: &PolicyConfig, vars: &VarMap, training: Value) -> Result<(), CheckpointError> {
    let io = |e: &dyn std::fmt::Display| CheckpointError::Io { path: dir.to_path_buf(), message: e.to_string() };
    std::fs::create_dir_all(dir).map_err(|e| io(&e))?;
    let tensors: Result<std::collections::HashMap<String, candle::Tensor>, candle::Error> =
        vars.data().lock().expect("variable map lock poisoned").iter().map(|(name, var)| Ok((name.clone(), var.as_tensor().to_dtype(candle::DType::F16)?))).collect();
    candle::safetensors::save(&tensors.map_err(|e| io(&e))?, dir.join("policy.safetensors")).map_err(|e| io(&e))?;
    let json = serde_json::json!({ "policy": config, "training": training });
    std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(&json).expect("json")).map_err(|e| io(&e))
}

/// Loads a checkpoint directory. The config's switches decide the network's shape; a
/// weight file that does not match it is an error naming the checkpoint.
pub fn load(dir: &Path, dev: &Device) -> Result<Checkpoint, CheckpointError> {
    let path = dir.to_path_buf();
    let io = |e: &dyn std::fmt::Display| CheckpointError::Io { path: path.clone(), message: e.to_string() };
    let text = std::fs::read_to_string(dir.join("config.json")).map_err(|e| io(&format!("config.json: {e} (train one with `sagenav train … --out {}`)", dir.display())))?;
    let json: Value = serde_json::from_str(&text).map_err(|e| CheckpointError::Config { path: path.clone(), message: e.to_string() })?;
    let config: PolicyConfig = serde_json::from_value(json.get("policy").cloned().unwrap_or(Value::Null)).map_err(|e| CheckpointError::Config { path: path.clone(), message: format!("policy: {e}") })?;
    let weights = dir.join("policy.safetensors");
    let bytes = std::fs::read(&weights).map_err(|e| io(&format!("policy.safetensors: {e}")))?;
    let sha256 = Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
    let vars = VarMap::new();
    let weights_err = |e: candle::Error| CheckpointError::Weights { path: path.clone(), message: e.to_string() };
    Policy::new(config.clone(), VarBuilder::from_varmap(&vars, candle::DType::F32, dev)).map_err(weights_err)?;
    set_weights(dir, &bytes, &vars, dev)?;
    // A loaded checkpoint is run, not trained (`train --init` uses `load_weights_into`):
    // its network is built over plain tensors, so candle records no backward graph, and
    // the encoder's weights are stacked once, and every product's weights stay in f16,
    // as they are stored (`Policy::compact`).
    let plain = vars.data().lock().expect("variable map lock poisoned").iter().map(|(name, var)| (name.clone(), var.as_tensor().detach())).collect();
    let mut policy = Policy::new(config, VarBuilder::from_tensors(plain, candle::DType::F32, dev)).map_err(weights_err)?;
    policy.compact().map_err(weights_err)?;
    Ok(Checkpoint { policy, vars, dir: path, sha256, training: json.get("training").cloned().unwrap_or(Value::Null) })
}

/// Sets every variable of `vars` (an f32 network) from `dir`'s stored weights, converting
/// them from f16: how training starts from a checkpoint (`--init`). A variable the file
/// lacks, or of another shape, is an error naming the checkpoint and the tensor — with
/// one exception: a network that reads the last action or the ego map
/// (`PolicyConfig::last_action`, `ego_map`) starts from one that does not. Its first
/// LSTM layer's input weights are widened with zero columns for the new inputs, and the
/// ego map's encoder keeps its fresh weights, so it computes exactly what the old one did.
pub fn load_weights_into(dir: &Path, vars: &VarMap, dev: &Device) -> Result<(), CheckpointError> {
    let weights = dir.join("policy.safetensors");
    let bytes = std::fs::read(&weights).map_err(|e| CheckpointError::Io { path: dir.to_path_buf(), message: format!("policy.safetensors: {e}") })?;
    set_weights_widening(dir, &bytes, vars, dev, &[WIDENED_ON_INIT], &[NEW_ON_INIT])
}

/// The one weight `--init` may widen: the first LSTM layer's input-to-hidden matrix,
/// whose last columns read the last action and the ego map's code.
pub const WIDENED_ON_INIT: &str = "lstm0.weight_ih_l0";
/// The module `--init` may find missing from the stored network: the ego map's encoder.
pub const NEW_ON_INIT: &str = "ego_map.";

fn set_weights(dir: &Path, bytes: &[u8], vars: &VarMap, dev: &Device) -> Result<(), CheckpointError> {
    set_weights_widening(dir, bytes, vars, dev, &[], &[])
}

/// As [`set_weights`]; a matrix named in `widen` that is stored narrower than the variable
/// (same rows, fewer columns) fills the variable's first columns, the rest zero, and a
/// variable under a prefix in `new` that is not stored keeps its value.
fn set_weights_widening(dir: &Path, bytes: &[u8], vars: &VarMap, dev: &Device, widen: &[&str], new: &[&str]) -> Result<(), CheckpointError> {
    let bad = |message: String| CheckpointError::Weights { path: dir.to_path_buf(), message };
    let stored = candle::safetensors::load_buffer(bytes, dev).map_err(|e| bad(e.to_string()))?;
    for (name, var) in vars.data().lock().expect("variable map lock poisoned").iter() {
        let Some(t) = stored.get(name) else {
            if new.iter().any(|p| name.starts_with(p)) {
                continue;
            }
            return Err(bad(format!("no tensor `{name}`")));
        };
        let mut t = t.to_dtype(candle::DType::F32).map_err(|e| bad(format!("`{name}`: {e}")))?;
        if let (true, &[rows, have], &[want_rows, want]) = (widen.contains(&name.as_str()), t.dims(), var.as_tensor().dims()) {
            if rows == want_rows && have < want {
                let pad = candle::Tensor::zeros((rows, want - have), candle::DType::F32, dev).map_err(|e| bad(format!("`{name}`: {e}")))?;
                t = candle::Tensor::cat(&[&t, &pad], 1).map_err(|e| bad(format!("`{name}`: {e}")))?;
            }
        }
        var.set(&t).map_err(|e| bad(format!("`{name}`: {e}")))?;
    }
    Ok(())
}

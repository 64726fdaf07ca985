//! ONNX Runtime plumbing shared by every model: one process-wide environment loaded from the
//! `onnxruntime` shared library (`load-dynamic`), sessions created once per model file and
//! shared behind a mutex, and checked conversions between flat buffers and tensors.
//!
//! Invariants: the dylib is loaded at most once per process (the first caller's path wins; a
//! later different path is reported, not silently ignored); every session checks at load time
//! that the inputs and outputs the caller needs exist with the expected element type, so a wrong
//! export fails with a message naming the file and the tensor instead of at the first run.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::session::Session;
use ort::value::{DynValue, Tensor, TensorElementType, ValueType};

use super::PerceiveError;
use super::config::{PerceiveConfig, Provider};

static ENV: OnceLock<Result<(PathBuf, ort::environment::Environment), String>> = OnceLock::new();

/// Where the ONNX Runtime library is expected: the config's `ort_dylib`, else `ORT_DYLIB_PATH`.
pub fn dylib_path(cfg: &PerceiveConfig) -> Option<PathBuf> {
    cfg.ort_dylib.clone().or_else(|| {
        std::env::var_os("ORT_DYLIB_PATH")
            .filter(|s| !s.is_empty())
            .map(PathBuf::from)
    })
}

/// The process-wide ONNX Runtime environment, loading the library on first use.
pub fn environment(
    cfg: &PerceiveConfig,
) -> Result<&'static ort::environment::Environment, PerceiveError> {
    let want = dylib_path(cfg).ok_or_else(|| PerceiveError::Model {
        model: "onnxruntime".into(),
        message: "no ONNX Runtime library: set ORT_DYLIB_PATH or [perceive] ort_dylib \
                  (scripts/setup_models.sh prints the path)"
            .into(),
    })?;
    let got = ENV.get_or_init(|| {
        if !want.is_file() {
            return Err(format!("{}: no such file", want.display()));
        }
        let builder = ort::init_from(&want).map_err(|e| format!("{}: {e}", want.display()))?;
        let env = builder
            .with_name("gaussiangraph")
            .build()
            .map_err(|e| format!("{}: {e}", want.display()))?;
        Ok((want.clone(), env))
    });
    match got {
        Ok((path, env)) => {
            if *path != want {
                tracing::warn!(loaded = %path.display(), requested = %want.display(),
                    "ONNX Runtime already loaded from another path; using it");
            }
            Ok(env)
        }
        Err(message) => Err(PerceiveError::Model {
            model: "onnxruntime".into(),
            message: message.clone(),
        }),
    }
}

/// One output tensor: shape and f32 data in C order.
pub type Output = (Vec<usize>, Vec<f32>);

/// What a caller requires of one model input or output.
#[derive(Debug, Clone, Copy)]
pub struct Port<'a> {
    pub name: &'a str,
    pub ty: TensorElementType,
}

/// One loaded model: the session (runs are serialised, ONNX Runtime parallelises inside a run)
/// and its declared input and output shapes (-1 = dynamic).
pub struct OnnxModel {
    pub path: PathBuf,
    session: Mutex<Session>,
    pub inputs: Vec<(String, TensorElementType, Vec<i64>)>,
    pub outputs: Vec<(String, TensorElementType, Vec<i64>)>,
}

impl std::fmt::Debug for OnnxModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxModel")
            .field("path", &self.path)
            .field("inputs", &self.inputs)
            .finish()
    }
}

fn ports(outlets: &[ort::value::Outlet]) -> Vec<(String, TensorElementType, Vec<i64>)> {
    outlets
        .iter()
        .filter_map(|o| match o.dtype() {
            ValueType::Tensor { ty, shape, .. } => {
                Some((o.name().to_string(), *ty, shape.to_vec()))
            }
            _ => None,
        })
        .collect()
}

impl OnnxModel {
    /// Load `path` with the configured provider and thread count.
    pub fn load(cfg: &PerceiveConfig, path: &Path) -> Result<OnnxModel, PerceiveError> {
        let env = environment(cfg)?;
        let model_err = |message: String| PerceiveError::Model {
            model: path.display().to_string(),
            message,
        };
        if !path.is_file() {
            return Err(model_err("no such model file".into()));
        }
        let mut builder = Session::builder(env).map_err(|e| model_err(e.to_string()))?;
        if cfg.intra_threads > 0 {
            builder = builder
                .with_intra_threads(cfg.intra_threads)
                .map_err(|e| model_err(e.to_string()))?;
        }
        if cfg.provider == Provider::Cuda {
            let ep = ort::ep::CUDA::default()
                .with_device_id(cfg.cuda_device)
                .build()
                .error_on_failure();
            builder = builder
                .with_execution_providers([ep])
                .map_err(|e| model_err(format!("CUDA execution provider unavailable: {e}")))?;
        }
        let session = builder
            .commit_from_file(path)
            .map_err(|e| model_err(e.to_string()))?;
        let inputs = ports(session.inputs());
        let outputs = ports(session.outputs());
        Ok(OnnxModel {
            path: path.to_path_buf(),
            session: Mutex::new(session),
            inputs,
            outputs,
        })
    }

    fn err(&self, message: impl Into<String>) -> PerceiveError {
        PerceiveError::Model {
            model: self.path.display().to_string(),
            message: message.into(),
        }
    }

    /// Fail unless every required input and output exists with the required element type.
    pub fn require(&self, inputs: &[Port<'_>], outputs: &[Port<'_>]) -> Result<(), PerceiveError> {
        for (kind, list, want) in [
            ("input", &self.inputs, inputs),
            ("output", &self.outputs, outputs),
        ] {
            for p in want {
                match list.iter().find(|(n, _, _)| n == p.name) {
                    None => {
                        let have: Vec<&str> = list.iter().map(|(n, _, _)| n.as_str()).collect();
                        return Err(
                            self.err(format!("no {kind} named {:?} (has {have:?})", p.name))
                        );
                    }
                    Some((_, ty, _)) if *ty != p.ty => {
                        return Err(self.err(format!(
                            "{kind} {:?} is {ty:?}, expected {:?}",
                            p.name, p.ty
                        )));
                    }
                    _ => {}
                }
            }
        }
        Ok(())
    }

    /// Element type of input `name`, if it exists.
    pub fn input_type(&self, name: &str) -> Option<TensorElementType> {
        self.inputs
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, t, _)| *t)
    }

    /// Declared shape of input `name`.
    pub fn input_shape(&self, name: &str) -> Option<&[i64]> {
        self.inputs
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, _, s)| s.as_slice())
    }

    /// Run with named inputs; return the named outputs as (shape, f32 data).
    pub fn run_f32(
        &self,
        inputs: Vec<(&str, DynValue)>,
        outputs: &[&str],
    ) -> Result<Vec<Output>, PerceiveError> {
        let mut session = self
            .session
            .lock()
            .map_err(|_| self.err("session mutex poisoned"))?;
        let named: Vec<(
            std::borrow::Cow<'_, str>,
            ort::session::SessionInputValue<'_>,
        )> = inputs
            .into_iter()
            .map(|(n, v)| (std::borrow::Cow::Borrowed(n), v.into()))
            .collect();
        let out = session
            .run(named)
            .map_err(|e| self.err(format!("run failed: {e}")))?;
        let mut res = Vec::with_capacity(outputs.len());
        for name in outputs {
            let v = out
                .get(name)
                .ok_or_else(|| self.err(format!("run produced no output {name:?}")))?;
            let (shape, data) = v
                .try_extract_tensor::<f32>()
                .map_err(|e| self.err(format!("output {name:?}: {e}")))?;
            let shape: Vec<usize> = shape.iter().map(|d| (*d).max(0) as usize).collect();
            res.push((shape, data.to_vec()));
        }
        Ok(res)
    }
}

/// A tensor from a flat buffer; the length must match the shape.
pub fn tensor<T: ort::value::PrimitiveTensorElementType + Clone + std::fmt::Debug + 'static>(
    shape: &[usize],
    data: Vec<T>,
) -> Result<DynValue, PerceiveError> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        return Err(PerceiveError::Model {
            model: "tensor".into(),
            message: format!("shape {shape:?} needs {n} values, got {}", data.len()),
        });
    }
    Tensor::from_array((shape.to_vec(), data))
        .map(|t| t.into_dyn())
        .map_err(|e| PerceiveError::Model {
            model: "tensor".into(),
            message: e.to_string(),
        })
}

/// Integer token tensor in whichever integer type the model declares (i32 or i64).
pub fn int_tensor(
    ty: TensorElementType,
    shape: &[usize],
    data: &[i64],
) -> Result<DynValue, PerceiveError> {
    match ty {
        TensorElementType::Int32 => tensor(shape, data.iter().map(|v| *v as i32).collect()),
        TensorElementType::Int64 => tensor(shape, data.to_vec()),
        other => Err(PerceiveError::Model {
            model: "tensor".into(),
            message: format!("integer input declared as {other:?}; expected Int32 or Int64"),
        }),
    }
}

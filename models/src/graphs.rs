//! Checks of the four ONNX graphs against the manifest, from the sessions' own
//! metadata: every declared tensor exists with the right dtype and shape, axis 0
//! is a dynamic batch axis, and the feature widths agree from graph to graph.

use std::path::Path;

use ort::session::Session;
use ort::value::{Outlet, TensorElementType};

use crate::error::PackageError;

/// One expected tensor: name, element type, and the dims after the batch axis
/// (`None` where any static size is accepted and reported back).
pub(crate) struct Expect<'a> {
    pub name: &'a str,
    pub ty: TensorElementType,
    pub dims: Vec<Option<i64>>,
}

impl<'a> Expect<'a> {
    pub fn f32(name: &'a str, dims: &[Option<i64>]) -> Self {
        Self { name, ty: TensorElementType::Float32, dims: dims.to_vec() }
    }

    pub fn i64(name: &'a str, dims: &[Option<i64>]) -> Self {
        Self { name, ty: TensorElementType::Int64, dims: dims.to_vec() }
    }
}

/// Checks that `session` has exactly the `inputs` and at least the `outputs`;
/// returns the static dims (after batch) of each expected output.
pub(crate) fn check(path: &Path, session: &Session, inputs: &[Expect<'_>], outputs: &[Expect<'_>]) -> Result<Vec<Vec<i64>>, PackageError> {
    let err = |tensor: &str, message: String| PackageError::Tensor { path: path.to_owned(), tensor: tensor.to_owned(), message };
    let names = |outlets: &[Outlet]| outlets.iter().map(|o| o.name().to_owned()).collect::<Vec<_>>().join(", ");
    for outlet in session.inputs() {
        if !inputs.iter().any(|e| e.name == outlet.name()) {
            return Err(err(
                outlet.name(),
                format!(
                    "the graph takes this input but the manifest does not feed it (manifest feeds: {})",
                    inputs.iter().map(|e| e.name).collect::<Vec<_>>().join(", ")
                ),
            ));
        }
    }
    for expect in inputs {
        let outlet = session.inputs().iter().find(|o| o.name() == expect.name).ok_or_else(|| {
            err(
                expect.name,
                format!("declared in the manifest but the graph has no such input (graph inputs: {})", names(session.inputs())),
            )
        })?;
        check_outlet(outlet, expect).map_err(|m| err(expect.name, format!("input {m}")))?;
    }
    let mut dims = Vec::with_capacity(outputs.len());
    for expect in outputs {
        let outlet = session.outputs().iter().find(|o| o.name() == expect.name).ok_or_else(|| {
            err(
                expect.name,
                format!("declared in the manifest but the graph has no such output (graph outputs: {})", names(session.outputs())),
            )
        })?;
        dims.push(check_outlet(outlet, expect).map_err(|m| err(expect.name, format!("output {m}")))?);
    }
    Ok(dims)
}

fn check_outlet(outlet: &Outlet, expect: &Expect<'_>) -> Result<Vec<i64>, String> {
    let ty = outlet.dtype().tensor_type().ok_or_else(|| "is not a tensor".to_owned())?;
    if ty != expect.ty {
        return Err(format!("has element type {ty:?}, expected {:?}", expect.ty));
    }
    let shape = outlet.dtype().tensor_shape().ok_or_else(|| "has no shape".to_owned())?;
    let want_rank = expect.dims.len() + 1;
    let describe = |s: &[i64]| {
        let d: Vec<String> = s.iter().map(|d| if *d < 0 { "?".into() } else { d.to_string() }).collect();
        format!("[{}]", d.join(", "))
    };
    if shape.len() != want_rank {
        return Err(format!("has shape {} (rank {}), expected rank {want_rank} [batch, ...]", describe(shape), shape.len()));
    }
    if shape[0] >= 0 {
        return Err(format!(
            "has a static batch axis ({}); axis 0 must be dynamic (export with dynamic_axes={{name: {{0: \"batch\"}}}})",
            describe(shape)
        ));
    }
    for (axis, (got, want)) in shape[1..].iter().zip(&expect.dims).enumerate() {
        if *got < 0 {
            return Err(format!("has a dynamic axis {} in {}; only the batch axis may be dynamic", axis + 1, describe(shape)));
        }
        if let Some(want) = want
            && got != want
        {
            let exp: Vec<String> = expect.dims.iter().map(|d| d.map_or("*".into(), |d| d.to_string())).collect();
            return Err(format!("has shape {}, expected [batch, {}]", describe(shape), exp.join(", ")));
        }
    }
    Ok(shape[1..].to_vec())
}

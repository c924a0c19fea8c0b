//! The numpy side of the pickle reader: the few callables numpy pickles name, and turning
//! the resulting values into float matrices.
//!
//! Only these globals do anything: `numpy.{_core,core}.multiarray._reconstruct` and
//! `.scalar`, `numpy.{_core,core}.numeric._frombuffer` (protocol 5), `numpy.dtype`,
//! `_codecs.encode` (protocol-2 bytes) and `bytearray`. Any other class becomes an opaque
//! value: parsed past, never called.

use std::cell::RefCell;
use std::rc::Rc;

use super::pickle::{Array, Dtype, Value};

fn is_numpy(module: &str, sub: &str) -> bool {
    module == format!("numpy.core.{sub}") || module == format!("numpy._core.{sub}")
}

fn arg(args: &Value, i: usize) -> Option<Value> {
    match args {
        Value::Tuple(t) => t.get(i).cloned(),
        _ => None,
    }
}

/// Applies `func(*args)` for the callables numpy pickles use.
pub(crate) fn reduce(func: &Value, args: &Value) -> Result<Value, String> {
    let Value::Global(module, name) = func else { return Ok(Value::Opaque) };
    let (m, n) = (&**module, &**name);
    if is_numpy(m, "multiarray") && n == "_reconstruct" {
        return Ok(Value::Array(Rc::new(RefCell::new(Array::default()))));
    }
    if m == "numpy" && n == "dtype" {
        let Some(Value::Str(s)) = arg(args, 0) else { return Err("numpy.dtype without a type string".into()) };
        return Ok(Value::Dtype(Rc::new(RefCell::new(parse_dtype(&s)?))));
    }
    if m == "_codecs" && n == "encode" {
        // Protocol 2 stores bytes as a latin-1 string plus this call.
        let Some(Value::Str(s)) = arg(args, 0) else { return Err("_codecs.encode without a string".into()) };
        let bytes: Result<Vec<u8>, String> =
            s.chars().map(|c| u8::try_from(u32::from(c)).map_err(|_| "non latin-1 char".to_string())).collect();
        return Ok(Value::Bytes(Rc::from(bytes?)));
    }
    if (m == "builtins" || m == "__builtin__") && (n == "bytearray" || n == "bytes") {
        return Ok(match arg(args, 0) {
            Some(Value::Bytes(b)) => Value::Bytes(b),
            None => Value::Bytes(Rc::from(Vec::new())),
            Some(_) => Value::Opaque,
        });
    }
    if is_numpy(m, "numeric") && n == "_frombuffer" {
        let (Some(Value::Bytes(b)), Some(Value::Dtype(d)), Some(shape)) = (arg(args, 0), arg(args, 1), arg(args, 2))
        else {
            return Err("_frombuffer(buffer, dtype, shape, order) expected".into());
        };
        let fortran = matches!(arg(args, 3), Some(Value::Str(s)) if &*s == "F");
        let d = d.borrow().clone();
        let arr = fill(&shape_of(&shape)?, &d, fortran, &b)?;
        return Ok(Value::Array(Rc::new(RefCell::new(arr))));
    }
    if is_numpy(m, "multiarray")
        && n == "scalar"
        && let (Some(Value::Dtype(d)), Some(Value::Bytes(b))) = (arg(args, 0), arg(args, 1))
    {
        let d = d.borrow().clone();
        let a = fill(&[], &d, false, &b)?;
        return Ok(a.data.first().map_or(Value::Opaque, |&v| Value::Float(v)));
    }
    Ok(Value::Opaque)
}

/// Applies `obj.__setstate__(state)` for ndarrays and dtypes; returns the work done.
pub(crate) fn build(obj: &Value, state: &Value) -> Result<u64, String> {
    match obj {
        Value::Array(a) => {
            let (Some(shape), Some(Value::Dtype(d)), Some(fortran), Some(data)) =
                (arg(state, 1), arg(state, 2), arg(state, 3), arg(state, 4))
            else {
                return Err("ndarray state is not (version, shape, dtype, is_fortran, data)".into());
            };
            let Value::Bytes(raw) = data else {
                return Err("ndarray of objects (dtype 'O') is not supported".into());
            };
            let fortran = matches!(fortran, Value::Bool(true) | Value::Int(1));
            let d = d.borrow().clone();
            let filled = fill(&shape_of(&shape)?, &d, fortran, &raw)?;
            let cost = filled.data.len() as u64;
            *a.try_borrow_mut().map_err(|_| "array is borrowed")? = filled;
            Ok(cost)
        }
        Value::Dtype(d) => {
            if let Some(Value::Str(order)) = arg(state, 1) {
                d.try_borrow_mut().map_err(|_| "dtype is borrowed")?.big_endian = &*order == ">";
            }
            Ok(1)
        }
        _ => Ok(0),
    }
}

fn parse_dtype(s: &str) -> Result<Dtype, String> {
    let (big_endian, rest) = match s.as_bytes().first() {
        Some(b'>') => (true, &s[1..]),
        Some(b'<' | b'=' | b'|') => (false, &s[1..]),
        _ => (false, s),
    };
    let mut chars = rest.chars();
    let kind = chars.next().ok_or("empty dtype")? as u32;
    let size: usize = chars.as_str().parse().map_err(|_| format!("unsupported dtype {s:?}"))?;
    let kind = u8::try_from(kind).map_err(|_| format!("unsupported dtype {s:?}"))?;
    let ok = match kind {
        b'f' => matches!(size, 4 | 8),
        b'i' | b'u' => matches!(size, 1 | 2 | 4 | 8),
        _ => false,
    };
    if !ok {
        return Err(format!("unsupported dtype {s:?} (float32/float64/ints only)"));
    }
    Ok(Dtype { kind, size, big_endian })
}

fn shape_of(v: &Value) -> Result<Vec<usize>, String> {
    let Value::Tuple(t) = v else { return Err("array shape is not a tuple".into()) };
    t.iter()
        .map(|d| match d {
            Value::Int(n) if *n >= 0 => usize::try_from(*n).map_err(|_| "shape overflow".to_string()),
            _ => Err("array shape entry is not a non-negative int".into()),
        })
        .collect()
}

/// Decodes `raw` as an array of `shape` (row-major result, whatever the stored order).
fn fill(shape: &[usize], d: &Dtype, fortran: bool, raw: &[u8]) -> Result<Array, String> {
    let n = shape.iter().try_fold(1usize, |acc, &x| acc.checked_mul(x)).ok_or("array size overflows")?;
    // Checked before allocating: the data must really be in the file.
    if n.checked_mul(d.size) != Some(raw.len()) {
        return Err(format!(
            "array {shape:?} of {}-byte items needs {} bytes, has {}",
            d.size,
            n.saturating_mul(d.size),
            raw.len()
        ));
    }
    let mut data: Vec<f64> = raw.chunks_exact(d.size).map(|c| element(d, c)).collect();
    if fortran && shape.len() == 2 {
        let (rows, cols) = (shape[0], shape[1]);
        let col_major = data;
        data = (0..rows * cols).map(|k| col_major[(k % cols) * rows + k / cols]).collect();
    } else if fortran && shape.len() > 2 {
        return Err("Fortran-ordered arrays with more than 2 dimensions are not supported".into());
    }
    Ok(Array { shape: shape.to_vec(), data, filled: true })
}

fn element(d: &Dtype, c: &[u8]) -> f64 {
    let mut b = [0u8; 8];
    if d.big_endian {
        b[8 - d.size..].copy_from_slice(c);
        b[..8 - d.size].fill(0);
    } else {
        b[..d.size].copy_from_slice(c);
    }
    let word = if d.big_endian { u64::from_be_bytes(b) } else { u64::from_le_bytes(b) };
    let bits = d.size * 8;
    match (d.kind, d.size) {
        (b'f', 4) => f64::from(f32::from_bits(word as u32)),
        (b'f', _) => f64::from_bits(word),
        (b'i', 8) => word as i64 as f64,
        (b'i', _) => (((word << (64 - bits)) as i64) >> (64 - bits)) as f64,
        _ => word as f64,
    }
}

/// A value as a float matrix: ndarrays, or (nested) lists/tuples of numbers up to 2-D.
pub(crate) fn as_matrix(v: &Value) -> Result<(Vec<usize>, Vec<f64>), String> {
    fn num(v: &Value) -> Option<f64> {
        match v {
            Value::Float(f) => Some(*f),
            Value::Int(i) => Some(*i as f64),
            _ => None,
        }
    }
    fn items(v: &Value) -> Option<Vec<Value>> {
        match v {
            Value::List(l) => l.try_borrow().ok().map(|l| l.clone()),
            Value::Tuple(t) => Some(t.to_vec()),
            _ => None,
        }
    }
    if let Value::Array(a) = v {
        let a = a.try_borrow().map_err(|_| "array is borrowed")?;
        if !a.filled {
            return Err("ndarray was never filled".into());
        }
        return Ok((a.shape.clone(), a.data.clone()));
    }
    let rows = items(v).ok_or("not an array or list")?;
    if rows.iter().all(|r| num(r).is_some()) {
        return Ok((vec![rows.len()], rows.iter().filter_map(num).collect()));
    }
    let mut data = Vec::new();
    let mut cols = None;
    for r in &rows {
        let row = items(r).ok_or("rows are neither numbers nor lists")?;
        if *cols.get_or_insert(row.len()) != row.len() {
            return Err("ragged nested list".into());
        }
        for x in &row {
            data.push(num(x).ok_or("non-numeric entry")?);
        }
    }
    Ok((vec![rows.len(), cols.unwrap_or(0)], data))
}

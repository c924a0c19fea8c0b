//! A small pickle reader for GNM `traj_data.pkl`: a dict of numpy float arrays.
//!
//! serde-pickle cannot build numpy arrays (they are `_reconstruct` + `BUILD` with a raw byte
//! state, or `_frombuffer` in protocol 5), so this interprets the opcode subset that
//! `pickle.dump` emits for dicts, lists, tuples, scalars and numpy ndarrays (protocols 2–5),
//! and nothing that could run code. Work and memory are bounded by the file size: every
//! opcode and every copied element costs budget, and every length is checked against the
//! bytes left before anything is allocated.

use std::cell::RefCell;
use std::rc::Rc;

/// A decoded pickle value; only what `traj_data.pkl` files contain is modelled.
#[derive(Debug, Clone)]
pub(crate) enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Tuple(Rc<[Value]>),
    /// Lists and dicts are shared and mutable, as in Python: the memo holds the same object.
    List(Rc<RefCell<Vec<Value>>>),
    Dict(Rc<RefCell<Vec<(Value, Value)>>>),
    Global(Rc<str>, Rc<str>),
    Dtype(Rc<RefCell<Dtype>>),
    Array(Rc<RefCell<Array>>),
    /// Anything else (unknown classes): parsed past, unusable.
    Opaque,
}

/// A numpy dtype restricted to what the reader converts.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Dtype {
    /// 'f', 'i' or 'u'.
    pub kind: u8,
    pub size: usize,
    pub big_endian: bool,
}

/// A numpy array converted to f64, row-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
    /// False until BUILD/_frombuffer filled it.
    pub filled: bool,
}

struct Vm<'a> {
    buf: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: Vec<Option<Value>>,
    budget: u64,
}

type R<T> = Result<T, (usize, String)>;

/// Parses a pickle; the error carries the byte offset of the failing opcode.
pub(crate) fn parse(buf: &[u8]) -> R<Value> {
    let mut vm = Vm {
        buf,
        pos: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: Vec::new(),
        budget: 64 * buf.len() as u64 + 100_000,
    };
    loop {
        let at = vm.pos;
        let op = vm.u8().map_err(|e| (at, e))?;
        vm.spend(1).map_err(|e| (at, e))?;
        match vm.step(op) {
            Ok(true) => {}
            Ok(false) => return vm.pop().map_err(|e| (at, e)),
            Err(e) => return Err((at, e)),
        }
    }
}

impl Vm<'_> {
    fn spend(&mut self, n: u64) -> Result<(), String> {
        self.budget = self.budget.checked_sub(n).ok_or("pickle does more work than its size allows")?;
        Ok(())
    }
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if n > self.buf.len() - self.pos {
            return Err(format!("needs {n} bytes, {} left", self.buf.len() - self.pos));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn le(&mut self, n: usize) -> Result<u64, String> {
        let b = self.take(n)?;
        Ok(b.iter().rev().fold(0u64, |acc, &x| (acc << 8) | u64::from(x)))
    }
    fn len(&mut self, n: usize) -> Result<usize, String> {
        let v = self.le(n)?;
        usize::try_from(v).map_err(|_| "length overflows".to_string())
    }
    fn line(&mut self) -> Result<String, String> {
        let rest = &self.buf[self.pos..];
        let end = rest.iter().position(|&b| b == b'\n').ok_or("unterminated text line")?;
        let s = std::str::from_utf8(&rest[..end]).map_err(|_| "text line not UTF-8")?.to_string();
        self.pos += end + 1;
        Ok(s)
    }
    fn pop(&mut self) -> Result<Value, String> {
        self.stack.pop().ok_or_else(|| "stack underflow".into())
    }
    fn pop_mark(&mut self) -> Result<Vec<Value>, String> {
        let m = self.marks.pop().ok_or("no MARK")?;
        if m > self.stack.len() {
            return Err("MARK above stack".into());
        }
        Ok(self.stack.split_off(m))
    }
    fn push(&mut self, v: Value) {
        self.stack.push(v);
    }
    fn memo_put(&mut self, i: usize) -> Result<(), String> {
        let top = self.stack.last().ok_or("memoize on empty stack")?.clone();
        if i > self.buf.len() {
            return Err("memo index larger than the file".into());
        }
        if i >= self.memo.len() {
            self.spend((i + 1 - self.memo.len()) as u64)?;
            self.memo.resize(i + 1, None);
        }
        self.memo[i] = Some(top);
        Ok(())
    }
    fn memo_get(&mut self, i: usize) -> Result<(), String> {
        let v = self.memo.get(i).cloned().flatten().ok_or_else(|| format!("memo {i} unset"))?;
        self.push(v);
        Ok(())
    }
    fn text(&mut self, n: usize) -> Result<(), String> {
        let s = std::str::from_utf8(self.take(n)?).map_err(|_| "string not UTF-8")?;
        let v = Value::Str(Rc::from(s));
        self.push(v);
        Ok(())
    }
    fn bytes(&mut self, n: usize) -> Result<(), String> {
        let v = Value::Bytes(Rc::from(self.take(n)?));
        self.push(v);
        Ok(())
    }
    fn tuple(&mut self, n: usize) -> Result<(), String> {
        if self.stack.len() < n {
            return Err("stack underflow".into());
        }
        let items = self.stack.split_off(self.stack.len() - n);
        self.push(Value::Tuple(Rc::from(items)));
        Ok(())
    }

    /// Executes one opcode; `Ok(false)` on STOP.
    fn step(&mut self, op: u8) -> Result<bool, String> {
        match op {
            0x80 => {
                let p = self.u8()?;
                if p > 5 {
                    return Err(format!("pickle protocol {p} is newer than 5"));
                }
            }
            0x95 => {
                self.le(8)?;
            }
            b'.' => return Ok(false),
            b'(' => self.marks.push(self.stack.len()),
            b'0' => {
                self.pop()?;
            }
            b'1' => {
                self.pop_mark()?;
            }
            b'2' => {
                let v = self.stack.last().ok_or("DUP on empty stack")?.clone();
                self.push(v);
            }
            b'N' => self.push(Value::None),
            0x88 => self.push(Value::Bool(true)),
            0x89 => self.push(Value::Bool(false)),
            b'K' => {
                let v = self.le(1)? as i64;
                self.push(Value::Int(v));
            }
            b'M' => {
                let v = self.le(2)? as i64;
                self.push(Value::Int(v));
            }
            b'J' => {
                let v = self.le(4)? as u32 as i32;
                self.push(Value::Int(i64::from(v)));
            }
            0x8a => {
                let n = self.len(1)?;
                let b = self.take(n)?;
                if n > 8 {
                    return Err("integer wider than 64 bits".into());
                }
                let mut v: i64 = if b.last().is_some_and(|&x| x & 0x80 != 0) { -1 } else { 0 };
                for &x in b.iter().rev() {
                    v = (v << 8) | i64::from(x);
                }
                self.push(Value::Int(v));
            }
            b'G' => {
                let b = self.take(8)?;
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                self.push(Value::Float(f64::from_be_bytes(a)));
            }
            b'I' => {
                let l = self.line()?;
                let v = match l.as_str() {
                    "00" => Value::Bool(false),
                    "01" => Value::Bool(true),
                    s => Value::Int(s.parse().map_err(|_| format!("bad INT {s:?}"))?),
                };
                self.push(v);
            }
            b'F' => {
                let l = self.line()?;
                self.push(Value::Float(l.parse().map_err(|_| format!("bad FLOAT {l:?}"))?));
            }
            b'X' => {
                let n = self.len(4)?;
                self.text(n)?;
            }
            0x8c => {
                let n = self.len(1)?;
                self.text(n)?;
            }
            0x8d => {
                let n = self.len(8)?;
                self.text(n)?;
            }
            b'C' | b'U' => {
                let n = self.len(1)?;
                self.bytes(n)?;
            }
            b'B' | b'T' => {
                let n = self.len(4)?;
                self.bytes(n)?;
            }
            0x8e | 0x96 => {
                let n = self.len(8)?;
                self.bytes(n)?;
            }
            b')' => self.push(Value::Tuple(Rc::from(Vec::new()))),
            0x85 => self.tuple(1)?,
            0x86 => self.tuple(2)?,
            0x87 => self.tuple(3)?,
            b't' => {
                let items = self.pop_mark()?;
                self.push(Value::Tuple(Rc::from(items)));
            }
            b']' | 0x8f => self.push(Value::List(Rc::new(RefCell::new(Vec::new())))),
            b'l' | 0x91 => {
                let items = self.pop_mark()?;
                self.push(Value::List(Rc::new(RefCell::new(items))));
            }
            b'}' => self.push(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
            b'd' => {
                let items = self.pop_mark()?;
                let d = pairs(items)?;
                self.push(Value::Dict(Rc::new(RefCell::new(d))));
            }
            b'a' => {
                let v = self.pop()?;
                self.extend(vec![v])?;
            }
            b'e' | 0x90 => {
                let items = self.pop_mark()?;
                self.extend(items)?;
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                self.set_items(vec![(k, v)])?;
            }
            b'u' => {
                let items = self.pop_mark()?;
                self.set_items(pairs(items)?)?;
            }
            0x94 => {
                let i = self.memo.len();
                self.memo_put(i)?;
            }
            b'q' => {
                let i = self.len(1)?;
                self.memo_put(i)?;
            }
            b'r' => {
                let i = self.len(4)?;
                self.memo_put(i)?;
            }
            b'p' => {
                let l = self.line()?;
                self.memo_put(l.parse().map_err(|_| "bad PUT index")?)?;
            }
            b'h' => {
                let i = self.len(1)?;
                self.memo_get(i)?;
            }
            b'j' => {
                let i = self.len(4)?;
                self.memo_get(i)?;
            }
            b'g' => {
                let l = self.line()?;
                self.memo_get(l.parse().map_err(|_| "bad GET index")?)?;
            }
            b'c' => {
                let module = self.line()?;
                let name = self.line()?;
                self.push(Value::Global(Rc::from(module), Rc::from(name)));
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                match (module, name) {
                    (Value::Str(m), Value::Str(n)) => self.push(Value::Global(m, n)),
                    _ => return Err("STACK_GLOBAL needs two strings".into()),
                }
            }
            b'R' => {
                let args = self.pop()?;
                let func = self.pop()?;
                let v = super::numpy::reduce(&func, &args)?;
                self.push(v);
            }
            0x81 => {
                let _args = self.pop()?;
                let _cls = self.pop()?;
                self.push(Value::Opaque);
            }
            b'b' => {
                let state = self.pop()?;
                let obj = self.stack.last().ok_or("BUILD on empty stack")?.clone();
                let cost = super::numpy::build(&obj, &state)?;
                self.spend(cost)?;
            }
            other => return Err(format!("unsupported pickle opcode 0x{other:02x}")),
        }
        Ok(true)
    }

    fn extend(&mut self, items: Vec<Value>) -> Result<(), String> {
        self.spend(items.len() as u64)?;
        match self.stack.last() {
            Some(Value::List(l)) => l.try_borrow_mut().map_err(|_| "list is borrowed")?.extend(items),
            Some(_) => {}
            None => return Err("APPEND on empty stack".into()),
        }
        Ok(())
    }

    fn set_items(&mut self, items: Vec<(Value, Value)>) -> Result<(), String> {
        self.spend(items.len() as u64)?;
        match self.stack.last() {
            Some(Value::Dict(d)) => d.try_borrow_mut().map_err(|_| "dict is borrowed")?.extend(items),
            Some(_) => {}
            None => return Err("SETITEM on empty stack".into()),
        }
        Ok(())
    }
}

fn pairs(items: Vec<Value>) -> Result<Vec<(Value, Value)>, String> {
    if !items.len().is_multiple_of(2) {
        return Err("odd number of dict items".into());
    }
    let mut out = Vec::with_capacity(items.len() / 2);
    let mut it = items.into_iter();
    while let (Some(k), Some(v)) = (it.next(), it.next()) {
        out.push((k, v));
    }
    Ok(out)
}

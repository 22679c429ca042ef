//! A small pickle interpreter: enough of the protocol (0..5 opcodes) that `torch.save` emits for state
//! dicts. It builds values, resolves `torch._utils._rebuild_tensor_v2` (and `_rebuild_parameter`) into
//! `TensorRef`s and `collections.OrderedDict` into dicts, and turns persistent ids into storage refs.
//! Anything else becomes an opaque value; nothing is executed.

use std::collections::HashMap;

/// A storage named by a persistent id `('storage', <dtype>Storage, key, location, numel)`.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageRef {
    pub dtype: String, // "FloatStorage", "BFloat16Storage", ...
    pub key: String,   // entry `<archive>/data/<key>`
    pub numel: usize,
}

/// A tensor view onto a storage (`_rebuild_tensor_v2(storage, offset, size, stride, ...)`).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    pub storage: StorageRef,
    pub offset: usize,
    pub size: Vec<usize>,
    pub stride: Vec<usize>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String, String),
    Storage(StorageRef),
    Tensor(TensorRef),
    /// A call we do not model (`func(args)`), kept opaque.
    Object(Box<Value>),
    Mark,
}

struct Reader<'a> {
    b: &'a [u8],
    p: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        if self.p + n > self.b.len() {
            return Err(format!("pickle truncated at byte {} (needs {n} more)", self.p));
        }
        let s = &self.b[self.p..self.p + n];
        self.p += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<usize, String> {
        let s = self.take(2)?;
        Ok(u16::from_le_bytes([s[0], s[1]]) as usize)
    }
    fn u32(&mut self) -> Result<usize, String> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize)
    }
    fn u64(&mut self) -> Result<usize, String> {
        let s = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        usize::try_from(u64::from_le_bytes(a)).map_err(|e| e.to_string())
    }
    fn line(&mut self) -> Result<String, String> {
        let start = self.p;
        while self.p < self.b.len() && self.b[self.p] != b'\n' {
            self.p += 1;
        }
        if self.p >= self.b.len() {
            return Err("pickle truncated inside a text line".into());
        }
        let s = String::from_utf8_lossy(&self.b[start..self.p]).into_owned();
        self.p += 1;
        Ok(s)
    }
    fn utf8(&mut self, n: usize) -> Result<String, String> {
        String::from_utf8(self.take(n)?.to_vec()).map_err(|e| format!("bad UTF-8 in pickle string: {e}"))
    }
}

fn as_usize(v: &Value, what: &str) -> Result<usize, String> {
    match v {
        Value::Int(i) if *i >= 0 => Ok(*i as usize),
        _ => Err(format!("{what}: expected a non-negative int, found {v:?}")),
    }
}

fn as_usizes(v: &Value, what: &str) -> Result<Vec<usize>, String> {
    match v {
        Value::Tuple(xs) | Value::List(xs) => xs.iter().map(|x| as_usize(x, what)).collect(),
        _ => Err(format!("{what}: expected a tuple, found {v:?}")),
    }
}

fn persistent_load(pid: Value) -> Result<Value, String> {
    let t = match pid {
        Value::Tuple(t) => t,
        other => return Err(format!("unsupported persistent id {other:?}")),
    };
    match t.as_slice() {
        [Value::Str(tag), Value::Global(_, dtype), key, _location, numel] if tag == "storage" => {
            let key = match key {
                Value::Str(s) => s.clone(),
                Value::Int(i) => i.to_string(),
                k => return Err(format!("storage key {k:?}")),
            };
            Ok(Value::Storage(StorageRef { dtype: dtype.clone(), key, numel: as_usize(numel, "storage numel")? }))
        }
        _ => Err(format!("unsupported persistent id {t:?}")),
    }
}

fn reduce(func: Value, args: Value) -> Result<Value, String> {
    let args_v = match &args {
        Value::Tuple(a) => a.clone(),
        _ => Vec::new(),
    };
    match &func {
        Value::Global(m, n) if m == "torch._utils" && n == "_rebuild_tensor_v2" => {
            let storage = match args_v.first() {
                Some(Value::Storage(s)) => s.clone(),
                other => return Err(format!("_rebuild_tensor_v2: first argument is {other:?}, not a storage")),
            };
            if args_v.len() < 4 {
                return Err("_rebuild_tensor_v2: too few arguments".into());
            }
            Ok(Value::Tensor(TensorRef {
                storage,
                offset: as_usize(&args_v[1], "storage offset")?,
                size: as_usizes(&args_v[2], "size")?,
                stride: as_usizes(&args_v[3], "stride")?,
            }))
        }
        Value::Global(m, n) if m == "torch._utils" && n == "_rebuild_parameter" => match args_v.into_iter().next() {
            Some(t @ Value::Tensor(_)) => Ok(t),
            other => Err(format!("_rebuild_parameter of {other:?}")),
        },
        Value::Global(m, n) if m == "collections" && n == "OrderedDict" => Ok(Value::Dict(Vec::new())),
        _ => Ok(Value::Object(Box::new(Value::Tuple(vec![func, args])))),
    }
}

/// Runs a pickle program and returns the value left by STOP.
pub fn unpickle(bytes: &[u8]) -> Result<Value, String> {
    let mut r = Reader { b: bytes, p: 0 };
    let mut stack: Vec<Value> = Vec::new();
    let mut memo: HashMap<usize, Value> = HashMap::new();
    let pop = |s: &mut Vec<Value>| s.pop().ok_or_else(|| "pickle stack underflow".to_string());
    let pop_mark = |s: &mut Vec<Value>| -> Result<Vec<Value>, String> {
        let m = s.iter().rposition(|v| *v == Value::Mark).ok_or("pickle: no MARK on the stack")?;
        let items = s.split_off(m + 1);
        s.pop();
        Ok(items)
    };
    loop {
        let op = r.u8()?;
        match op {
            0x80 => {
                r.u8()?; // PROTO
            }
            0x95 => {
                r.u64()?; // FRAME (length; frames are read inline)
            }
            b'.' => return pop(&mut stack), // STOP
            b'(' => stack.push(Value::Mark),
            b'}' => stack.push(Value::Dict(Vec::new())),
            b']' => stack.push(Value::List(Vec::new())),
            b')' => stack.push(Value::Tuple(Vec::new())),
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'K' => stack.push(Value::Int(r.u8()? as i64)),
            b'M' => stack.push(Value::Int(r.u16()? as i64)),
            b'J' => {
                let s = r.take(4)?;
                stack.push(Value::Int(i32::from_le_bytes([s[0], s[1], s[2], s[3]]) as i64));
            }
            0x8a => {
                // LONG1: n-byte little-endian two's complement
                let n = r.u8()? as usize;
                let s = r.take(n)?;
                if n > 8 {
                    return Err(format!("LONG1 of {n} bytes"));
                }
                let mut v: i64 = 0;
                for (i, &b) in s.iter().enumerate() {
                    v |= (b as i64) << (8 * i);
                }
                if n > 0 && n < 8 && s[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Value::Int(v));
            }
            b'G' => {
                let s = r.take(8)?;
                let mut a = [0u8; 8];
                a.copy_from_slice(s);
                stack.push(Value::Float(f64::from_be_bytes(a)));
            }
            b'X' => {
                let n = r.u32()?;
                stack.push(Value::Str(r.utf8(n)?));
            }
            0x8c => {
                let n = r.u8()? as usize;
                stack.push(Value::Str(r.utf8(n)?));
            }
            0x8d => {
                let n = r.u64()?;
                stack.push(Value::Str(r.utf8(n)?));
            }
            b'U' => {
                let n = r.u8()? as usize;
                stack.push(Value::Str(String::from_utf8_lossy(r.take(n)?).into_owned()));
            }
            b'T' => {
                let n = r.u32()?;
                stack.push(Value::Str(String::from_utf8_lossy(r.take(n)?).into_owned()));
            }
            b'C' => {
                let n = r.u8()? as usize;
                stack.push(Value::Bytes(r.take(n)?.to_vec()));
            }
            b'B' => {
                let n = r.u32()?;
                stack.push(Value::Bytes(r.take(n)?.to_vec()));
            }
            b'c' => {
                let module = r.line()?;
                let name = r.line()?;
                stack.push(Value::Global(module, name));
            }
            0x93 => {
                let name = pop(&mut stack)?;
                let module = pop(&mut stack)?;
                match (module, name) {
                    (Value::Str(m), Value::Str(n)) => stack.push(Value::Global(m, n)),
                    (m, n) => return Err(format!("STACK_GLOBAL of {m:?}, {n:?}")),
                }
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                stack.push(persistent_load(pid)?);
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let func = pop(&mut stack)?;
                stack.push(reduce(func, args)?);
            }
            0x81 => {
                let args = pop(&mut stack)?;
                let cls = pop(&mut stack)?;
                stack.push(reduce(cls, args)?);
            }
            b'b' => {
                // BUILD: state is applied to the object below; dict/tensor state (e.g. `_metadata`) is ignored.
                pop(&mut stack)?;
                if stack.is_empty() {
                    return Err("BUILD with an empty stack".into());
                }
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Value::Tuple(items));
            }
            0x85 => {
                let a = pop(&mut stack)?;
                stack.push(Value::Tuple(vec![a]));
            }
            0x86 => {
                let b = pop(&mut stack)?;
                let a = pop(&mut stack)?;
                stack.push(Value::Tuple(vec![a, b]));
            }
            0x87 => {
                let c = pop(&mut stack)?;
                let b = pop(&mut stack)?;
                let a = pop(&mut stack)?;
                stack.push(Value::Tuple(vec![a, b, c]));
            }
            b'l' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Value::List(items));
            }
            b'd' => {
                let items = pop_mark(&mut stack)?;
                let mut d = Vec::new();
                for kv in items.chunks(2) {
                    if let [k, v] = kv {
                        d.push((k.clone(), v.clone()));
                    }
                }
                stack.push(Value::Dict(d));
            }
            b'a' => {
                let v = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::List(l)) => l.push(v),
                    _ => return Err("APPEND to a non-list".into()),
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::List(l)) => l.extend(items),
                    _ => return Err("APPENDS to a non-list".into()),
                }
            }
            b's' => {
                let v = pop(&mut stack)?;
                let k = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::Dict(d)) => d.push((k, v)),
                    _ => return Err("SETITEM on a non-dict".into()),
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack)?;
                if items.len() % 2 != 0 {
                    return Err("SETITEMS with an odd number of items".into());
                }
                match stack.last_mut() {
                    Some(Value::Dict(d)) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            d.push((k, v));
                        }
                    }
                    Some(Value::Object(_)) => {} // items of an opaque object
                    _ => return Err("SETITEMS on a non-dict".into()),
                }
            }
            b'q' => {
                let i = r.u8()? as usize;
                memo.insert(i, stack.last().cloned().ok_or("BINPUT on an empty stack")?);
            }
            b'r' => {
                let i = r.u32()?;
                memo.insert(i, stack.last().cloned().ok_or("LONG_BINPUT on an empty stack")?);
            }
            0x94 => {
                let i = memo.len();
                memo.insert(i, stack.last().cloned().ok_or("MEMOIZE on an empty stack")?);
            }
            b'h' => {
                let i = r.u8()? as usize;
                stack.push(memo.get(&i).cloned().ok_or_else(|| format!("BINGET of unknown memo {i}"))?);
            }
            b'j' => {
                let i = r.u32()?;
                stack.push(memo.get(&i).cloned().ok_or_else(|| format!("LONG_BINGET of unknown memo {i}"))?);
            }
            b'0' => {
                pop(&mut stack)?;
            }
            b'1' => {
                pop_mark(&mut stack)?;
            }
            b'2' => {
                let v = stack.last().cloned().ok_or("DUP on an empty stack")?;
                stack.push(v);
            }
            other => return Err(format!("unsupported pickle opcode 0x{other:02x} at byte {}", r.p - 1)),
        }
    }
}

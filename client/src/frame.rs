//! `Frame`: a request under construction inside the loaned shared-memory sample. The views are written
//! straight into the sample (one copy from the camera buffer, or generated in place); `infer` sends it.

use std::mem::MaybeUninit;
use std::time::Duration;

use cleangate_schema::{
    monotonic_ns, RequestHeader, RequestKind, Response, ViewShape, MAX_INSTRUCTION_BYTES, MAX_PROPRIO, MAX_VIEWS,
    REQUEST_FLAG_RESET,
};
use iceoryx2::prelude::ipc;
use iceoryx2::request_mut::RequestMut;
use iceoryx2::request_mut_uninit::RequestMutUninit;

use crate::error::ClientError;

type Uninit = RequestMutUninit<ipc::Service, [MaybeUninit<u8>], RequestHeader, Response, ()>;
pub(crate) type Ready = RequestMut<ipc::Service, [u8], RequestHeader, Response, ()>;

pub struct Frame {
    request: Uninit,
    offsets: [usize; MAX_VIEWS + 1], // byte offset of view i; offsets[count] = payload length
    count: usize,
    written: u32, // bit i: view i fully written
}

impl Frame {
    pub(crate) fn new(mut request: Uninit, views: &[ViewShape]) -> Result<Frame, ClientError> {
        if views.is_empty() || views.len() > MAX_VIEWS {
            return Err(ClientError::Frame(format!("{} views, expected 1..={MAX_VIEWS}", views.len())));
        }
        let mut offsets = [0usize; MAX_VIEWS + 1];
        for (i, v) in views.iter().enumerate() {
            offsets[i + 1] = offsets[i] + v.bytes();
        }
        let header = request.user_header_mut();
        *header = RequestHeader { kind: RequestKind::Infer as u32, ..RequestHeader::default() };
        header.set_views(views);
        Ok(Frame { request, offsets, count: views.len(), written: 0 })
    }

    fn header(&mut self) -> &mut RequestHeader {
        self.request.user_header_mut()
    }

    /// The episode this chunk belongs to; `reset` starts it afresh (clears this controller's session).
    pub fn episode(&mut self, id: u64, reset: bool) -> &mut Self {
        let h = self.header();
        h.episode_id = id;
        h.flags = if reset { h.flags | REQUEST_FLAG_RESET } else { h.flags & !REQUEST_FLAG_RESET };
        self
    }

    /// W: the time until this controller's next request.
    pub fn actuation_window(&mut self, w: Duration) -> &mut Self {
        self.header().actuation_window_us = w.as_micros().min(u32::MAX as u128) as u32;
        self
    }

    pub fn proprio(&mut self, values: &[f32]) -> Result<&mut Self, ClientError> {
        if !self.header().set_proprio(values) {
            return Err(ClientError::Frame(format!("{} proprio values, at most {MAX_PROPRIO}", values.len())));
        }
        Ok(self)
    }

    pub fn instruction(&mut self, text: &str) -> Result<&mut Self, ClientError> {
        if !self.header().set_instruction(text) {
            return Err(ClientError::Frame(format!(
                "instruction is {} bytes, at most {MAX_INSTRUCTION_BYTES}",
                text.len()
            )));
        }
        Ok(self)
    }

    /// Copies one view (HWC RGB u8, exactly the shape given to `Client::frame`) into the sample.
    pub fn write_view(&mut self, index: usize, src: &[u8]) -> Result<&mut Self, ClientError> {
        let dst = self.view_uninit_mut(index)?;
        if dst.len() != src.len() {
            return Err(ClientError::Frame(format!(
                "view {index} is {} bytes, its shape needs {}",
                src.len(),
                dst.len()
            )));
        }
        // SAFETY: `MaybeUninit<u8>` has the layout of `u8`; both slices have the same length and do not
        // overlap (one is in this process's memory, the other in the loaned shared-memory sample).
        unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr() as *mut u8, src.len()) };
        self.written |= 1 << index;
        Ok(self)
    }

    /// Generates one view in place: `pixel(y, x)` gives the RGB of each pixel, written into the sample.
    pub fn fill_view(
        &mut self,
        index: usize,
        mut pixel: impl FnMut(usize, usize) -> [u8; 3],
    ) -> Result<&mut Self, ClientError> {
        let width = self.request.user_header().views[index.min(MAX_VIEWS - 1)].width as usize;
        let dst = self.view_uninit_mut(index)?;
        for (p, out) in dst.chunks_exact_mut(3).enumerate() {
            let rgb = pixel(p / width.max(1), p % width.max(1));
            out[0].write(rgb[0]);
            out[1].write(rgb[1]);
            out[2].write(rgb[2]);
        }
        self.written |= 1 << index;
        Ok(self)
    }

    /// The sample bytes of view `index`, uninitialised until written. Call `write_view` or `fill_view`
    /// instead when you can; after writing through this slice yourself, call `mark_written`.
    pub fn view_uninit_mut(&mut self, index: usize) -> Result<&mut [MaybeUninit<u8>], ClientError> {
        if index >= self.count {
            return Err(ClientError::Frame(format!("view {index} of a {}-view frame", self.count)));
        }
        let (a, b) = (self.offsets[index], self.offsets[index + 1]);
        Ok(&mut self.request.payload_mut()[a..b])
    }

    /// Declares that every byte of view `index` was written through `view_uninit_mut`.
    ///
    /// # Safety
    /// All bytes of that view must have been initialised; sending uninitialised memory is undefined behaviour.
    pub unsafe fn mark_written(&mut self, index: usize) {
        if index < self.count {
            self.written |= 1 << index;
        }
    }

    /// Stamps sequence and send time and hands the initialised request over for sending.
    pub(crate) fn finish(mut self, sequence: u64, prev_round_trip_us: u32) -> Result<Ready, ClientError> {
        let all = (1u32 << self.count) - 1;
        if self.written & all != all {
            return Err(ClientError::Frame(format!("views written {:#b} of {:#b}", self.written, all)));
        }
        self.header().sequence = sequence;
        self.header().prev_round_trip_us = prev_round_trip_us;
        // SAFETY: every view was written (checked above) and the views tile the payload exactly, so the
        // whole payload is initialised.
        let mut request = unsafe { self.request.assume_init() };
        request.user_header_mut().send_time_ns = monotonic_ns();
        Ok(request)
    }
}

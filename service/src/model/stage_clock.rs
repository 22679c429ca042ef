//! The stage clock of one serve (DESIGN §7: upload, vision, LLM, head). On a GPU the host returns from `embed`
//! and from the decoder long before the GPU has finished them (graph launches are asynchronous, and a sparse
//! serve selects its gate on the host while the vision graph runs), so host timestamps at those points put
//! the vision stage's GPU time into the LLM stage (session 6 saw "vision 0.41 ms" for a 3.1 ms vision
//! graph). Instead each boundary also records a timing event on the serve stream, and once the serve is done
//! the stages are the GPU time between the events: upload = serve start → the views' copy queued (what the
//! GPU waits for the host's checks and the copy), vision = → embeddings done, LLM = → decoder rows done
//! (including any wait of the GPU for the host's gate selection), head = the rest of the serve's wall time (the
//! head, the actions' copy to the host, un-normalisation). Nothing blocks before the serve's own final copy
//! (four events per serve: a few microseconds of host time). On the CPU (work is done when a call returns), or
//! if an event fails, the host timestamps are the stages.

use std::time::{Duration, Instant};

use cleangate_kernels::cuda_backend::StreamMark;
use cleangate_kernels::{Device, StreamRole};

use super::StageTimings;

/// The five boundaries of a serve: start, views uploaded, embeddings queued, decoder queued, done.
pub struct StageClock<'a> {
    device: &'a Device,
    /// Host time at each boundary passed so far (the later ones hold the start until then).
    host: [Instant; 5],
    marks: [Option<StreamMark>; 4],
}

impl<'a> StageClock<'a> {
    /// Starts the clock (boundary 0) on `device`'s serve stream.
    pub fn start(device: &'a Device) -> StageClock<'a> {
        let mut c = StageClock { device, host: [Instant::now(); 5], marks: [None, None, None, None] };
        c.boundary(0);
        super::upload_trace::begin();
        c
    }

    fn boundary(&mut self, i: usize) {
        self.host[i] = Instant::now();
        if i < 4 {
            // A failed event only costs the GPU clock of this serve (the host clock stands in).
            self.marks[i] = self.device.timing_mark(StreamRole::Serve).ok().flatten();
        }
    }

    /// The views' copy to the device is queued (boundary 1).
    pub fn uploaded(&mut self) {
        self.boundary(1);
        super::upload_trace::mark("uploaded_event");
        super::upload_trace::end();
    }

    /// The embeddings are queued (boundary 2).
    pub fn embedded(&mut self) {
        self.boundary(2);
    }

    /// The decoder's head rows are queued (boundary 3).
    pub fn decoded(&mut self) {
        self.boundary(3);
    }

    /// Once the serve's results are on the host: the GPU time its decoder's graphs waited for the host, summed
    /// over `waits` (`OftPolicy::take_decoder_launch_waits`; a first graph's wait counts from the embeddings'
    /// mark, the vision stage's end). Part of the LLM stage: ≈ the decoder's input copies (tens of µs) when the
    /// host is ahead, more when the gate selection or the launch's host work ends after the GPU's work before it.
    /// None on the CPU, op by op, or if an event failed.
    pub fn decoder_wait(&self, waits: &[super::gpu_llm::LaunchWait]) -> Option<Duration> {
        let embedded = self.marks[2].as_ref()?;
        if waits.is_empty() {
            return None;
        }
        let mut ms = 0.0f64;
        for w in waits {
            let from = w.ready.as_ref().unwrap_or(embedded);
            ms += f64::from(w.queued.ms_since_passed(from).ok()?.max(0.0));
        }
        Some(Duration::from_secs_f64(ms / 1e3))
    }

    /// The serve is done (boundary 4; its results are on the host): the stage times.
    pub fn finish(mut self) -> StageTimings {
        self.boundary(4);
        let h = |i: usize| self.host[i];
        let host = StageTimings { upload: h(1) - h(0), vision: h(2) - h(1), llm: h(3) - h(2), head: h(4) - h(3) };
        let [Some(m0), Some(m1), Some(m2), Some(m3)] = &self.marks else {
            return host;
        };
        // The serve's results are on the host, so its stream has passed every mark: one query a stage, no waits.
        let (Ok(u), Ok(v), Ok(l)) = (m1.ms_since_passed(m0), m2.ms_since_passed(m1), m3.ms_since_passed(m2)) else {
            return host;
        };
        let ms = |x: f32| Duration::from_secs_f64(f64::from(x.max(0.0)) / 1e3);
        let (upload, vision, llm) = (ms(u), ms(v), ms(l));
        StageTimings { upload, vision, llm, head: (h(4) - h(0)).saturating_sub(upload + vision + llm) }
    }
}

#[cfg(test)]
mod tests {
    use super::StageClock;
    use cleangate_kernels::Device;
    use std::time::Duration;

    /// On the CPU the stages are the host intervals between the boundaries, in order.
    #[test]
    fn cpu_stages_are_the_host_intervals() {
        let dev = Device::Cpu;
        let mut c = StageClock::start(&dev);
        std::thread::sleep(Duration::from_millis(3));
        c.uploaded();
        std::thread::sleep(Duration::from_millis(20));
        c.embedded();
        std::thread::sleep(Duration::from_millis(5));
        c.decoded();
        std::thread::sleep(Duration::from_millis(10));
        let t = c.finish();
        assert!(t.upload >= Duration::from_millis(3) && t.upload < t.vision, "{t:?}");
        assert!(t.vision >= Duration::from_millis(20) && t.vision < Duration::from_millis(200), "{t:?}");
        assert!(t.llm >= Duration::from_millis(5) && t.llm < t.vision, "{t:?}");
        assert!(t.head >= Duration::from_millis(10) && t.head < t.vision, "{t:?}");
    }
}

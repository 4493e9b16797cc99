//! The firmware on a Cortex-M: semihosting in and out, SysTick as the counter, a counting heap.
//!
//! Under QEMU with `-icount shift=0` every guest instruction advances virtual time by exactly
//! 1 ns, and SysTick (processor clock) counts that virtual time, so a SysTick tick is a fixed
//! number of instructions. The firmware does not assume it: it first times a loop of known
//! length twice (2 M and 4 M instructions, `subs`+`bne`) and prints the instructions per tick the
//! two give (`cal` line). Its costs (`cost` line) are ticks; the host multiplies.

use core::alloc::{GlobalAlloc, Layout};
use core::mem::MaybeUninit;
use core::panic::PanicInfo;
use core::sync::atomic::{AtomicU32, AtomicUsize, Ordering};

use cortex_m::peripheral::SYST;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::{ExceptionFrame, entry, exception};
use cortex_m_semihosting::{debug, hio, syscall};
use embedded_alloc::LlffHeap;

use totflow_firmware::app::{self, Board, Phase};

/// Heap for the estimator's construction-time buffers (measured use: the `heap` line).
const HEAP_SIZE: usize = 2 * 1024 * 1024;
/// The input file, relative to QEMU's working directory.
const INPUT: &[u8] = b"totflow-fw-input.bin\0";
/// Stack fill pattern for the high-water mark.
const PAINT: u32 = 0xC0DE_5AFE;

/// The heap, counting bytes in use, the peak and every allocation.
struct Counting {
    heap: LlffHeap,
    used: AtomicUsize,
    peak: AtomicUsize,
    allocs: AtomicUsize,
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        self.allocs.fetch_add(1, Ordering::Relaxed);
        let p = unsafe { self.heap.alloc(layout) };
        if !p.is_null() {
            let u = self.used.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            self.peak.fetch_max(u, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        self.used.fetch_sub(layout.size(), Ordering::Relaxed);
        unsafe { self.heap.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static HEAP: Counting = Counting {
    heap: LlffHeap::empty(),
    used: AtomicUsize::new(0),
    peak: AtomicUsize::new(0),
    allocs: AtomicUsize::new(0),
};

/// SysTick periods completed (its exception counts them).
static WRAPS: AtomicU32 = AtomicU32::new(0);
/// SysTick's reload: it counts down from here, a period of 2²⁴ ticks.
const RELOAD: u32 = 0x00FF_FFFF;

/// SysTick as a 64-bit count: periods counted by the exception, the rest read from the counter.
struct Ticks;

impl Ticks {
    fn now(&mut self) -> u64 {
        loop {
            let w = WRAPS.load(Ordering::Acquire);
            let v = SYST::get_current();
            // A wrap between the two reads has taken its exception by now: read again.
            if WRAPS.load(Ordering::Acquire) == w {
                return u64::from(w) * (u64::from(RELOAD) + 1) + u64::from(RELOAD - v);
            }
        }
    }
}

#[exception]
fn SysTick() {
    WRAPS.fetch_add(1, Ordering::Release);
}

/// The board: semihosting file in, buffered semihosting stdout out.
struct Mcu {
    fd: usize,
    out: [u8; 8192],
    len: usize,
    ticks: Ticks,
    host: Option<hio::HostStream>,
    /// Allocation count when the estimator was built and when counting began.
    allocs_at: [usize; 2],
}

impl Mcu {
    fn flush(&mut self) {
        if let Some(h) = self.host.as_mut() {
            let _ = h.write_all(&self.out[..self.len]);
        }
        self.len = 0;
    }
}

impl Board for Mcu {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, &'static str> {
        // SYS_READ returns the number of bytes *not* read.
        let left = unsafe { syscall!(READ, self.fd, buf.as_mut_ptr(), buf.len()) };
        if left > buf.len() {
            return Err("semihosting SYS_READ failed");
        }
        Ok(buf.len() - left)
    }
    fn write(&mut self, s: &str) {
        if self.len + s.len() > self.out.len() {
            self.flush();
        }
        if s.len() > self.out.len() {
            if let Some(h) = self.host.as_mut() {
                let _ = h.write_all(s.as_bytes());
            }
            return;
        }
        self.out[self.len..self.len + s.len()].copy_from_slice(s.as_bytes());
        self.len += s.len();
    }
    fn ticks(&mut self) -> u64 {
        self.ticks.now()
    }
    fn phase(&mut self, p: Phase) {
        let i = match p {
            Phase::Constructed => 0,
            Phase::Counting => 1,
        };
        self.allocs_at[i] = HEAP.allocs.load(Ordering::Relaxed);
    }
}

/// `n` iterations of `subs`+`bne`: 2·n instructions.
#[inline(never)]
fn spin(n: u32) {
    unsafe {
        core::arch::asm!("1:", "subs {0}, {0}, #1", "bne 1b", inout(reg) n => _, options(nomem, nostack));
    }
}

unsafe extern "C" {
    static mut __sheap: u32;
}

/// Fills the free RAM between the heap's static area end and the current stack with [`PAINT`].
fn paint_stack() -> (usize, usize) {
    let sp = cortex_m::register::msp::read() as usize;
    let lo = (&raw mut __sheap) as usize;
    let hi = sp - 256;
    let mut p = lo;
    while p < hi {
        unsafe { core::ptr::write_volatile(p as *mut u32, PAINT) };
        p += 4;
    }
    (lo, sp)
}

/// The deepest the stack went below `top` since [`paint_stack`].
fn stack_used(lo: usize, top: usize) -> usize {
    let mut p = lo;
    while p < top && unsafe { core::ptr::read_volatile(p as *const u32) } == PAINT {
        p += 4;
    }
    top - p
}

fn exit(ok: bool) -> ! {
    debug::exit(if ok {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    #[allow(clippy::empty_loop)]
    loop {}
}

#[entry]
fn main() -> ! {
    static mut HEAP_MEM: [MaybeUninit<u8>; HEAP_SIZE] = [MaybeUninit::uninit(); HEAP_SIZE];
    let (stack_lo, stack_top) = paint_stack();
    unsafe { HEAP.heap.init(HEAP_MEM.as_mut_ptr() as usize, HEAP_SIZE) };
    let mut cp = match cortex_m::Peripherals::take() {
        Some(p) => p,
        None => exit(false),
    };
    cp.SYST.set_clock_source(SystClkSource::Core);
    cp.SYST.set_reload(RELOAD);
    cp.SYST.clear_current();
    cp.SYST.enable_interrupt();
    cp.SYST.enable_counter();
    let host = hio::hstdout().ok();
    let fd = unsafe { syscall!(OPEN, INPUT.as_ptr(), 1, INPUT.len() - 1) };
    let mut mcu = Mcu {
        fd,
        out: [0; 8192],
        len: 0,
        ticks: Ticks,
        host,
        allocs_at: [0; 2],
    };
    if fd == usize::MAX {
        app::emit(
            &mut mcu,
            format_args!(
                "error: cannot open the input file totflow-fw-input.bin (semihosting SYS_OPEN)"
            ),
        );
        mcu.flush();
        exit(false);
    }
    // Calibration: instructions per SysTick tick, from two loops of known length.
    let mut cal = [0u64; 2];
    for (c, n) in cal.iter_mut().zip([1_000_000u32, 2_000_000]) {
        let t0 = mcu.ticks.now();
        spin(n);
        *c = mcu.ticks.now() - t0;
    }
    app::emit(
        &mut mcu,
        format_args!(
            "cal loop_insns=2000000,4000000 ticks={},{} ticks_per_2M_insns={}",
            cal[0],
            cal[1],
            cal[1] - cal[0]
        ),
    );
    let res = app::run(&mut mcu);
    let end = HEAP.allocs.load(Ordering::Relaxed);
    // No counted sample (a short input): the warm-up lasted to the end.
    let at = mcu.allocs_at;
    let counting = if at[1] == 0 { end } else { at[1] };
    let ok = match res {
        Ok(s) => {
            app::emit(
                &mut mcu,
                format_args!(
                    "cost counted_samples={} estimator_ticks={} fusion_ticks={} construction_ticks={}",
                    s.counted_samples, s.estimator_ticks, s.fusion_ticks, s.construction_ticks
                ),
            );
            true
        }
        Err(e) => {
            app::emit(&mut mcu, format_args!("error: {e}"));
            false
        }
    };
    app::emit(
        &mut mcu,
        format_args!(
            "heap peak_bytes={} in_use_at_end={} allocations_construction={} allocations_warmup={} allocations_counted={}",
            HEAP.peak.load(Ordering::Relaxed),
            HEAP.used.load(Ordering::Relaxed),
            at[0],
            counting - at[0],
            end - counting
        ),
    );
    app::emit(
        &mut mcu,
        format_args!("stack peak_bytes={}", stack_used(stack_lo, stack_top)),
    );
    mcu.flush();
    exit(ok)
}

#[exception]
unsafe fn HardFault(ef: &ExceptionFrame) -> ! {
    if let Ok(mut h) = hio::hstdout() {
        let _ = h.write_all(b"error: HardFault\n");
        let mut l = app::Line::new();
        let _ = core::fmt::Write::write_fmt(&mut l, format_args!("{ef:?}\n"));
        let _ = h.write_all(l.as_str().as_bytes());
    }
    exit(false)
}

#[panic_handler]
fn panic(info: &PanicInfo) -> ! {
    if let Ok(mut h) = hio::hstdout() {
        let mut l = app::Line::new();
        let _ = core::fmt::Write::write_fmt(&mut l, format_args!("error: panic: {info}\n"));
        let _ = h.write_all(l.as_str().as_bytes());
    }
    exit(false)
}

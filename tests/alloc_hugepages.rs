//! `contactgen::alloc::HugePageAlloc` as this test binary's global allocator (as the
//! `contactgen` binary installs it): large blocks are 2 MiB-aligned, zeroed where asked,
//! advised `MADV_HUGEPAGE` (the kernel's `THPeligible` flag of their mapping, where THP is not
//! `never`), and keep their contents across growth and shrinking; small blocks are untouched.
use contactgen::alloc::{active, HugePageAlloc, HUGE_MIN};

#[global_allocator]
static ALLOC: HugePageAlloc = HugePageAlloc;

const HUGE_PAGE: usize = 2 << 20;

#[test]
fn large_blocks_are_aligned_and_zeroed_small_ones_untouched() {
    if !cfg!(target_os = "linux") || std::env::var_os("CONTACTGEN_NO_HUGEPAGES").is_some() {
        return;
    }
    let n = HUGE_MIN / 4 + 12345; // not a whole number of pages
    for _ in 0..3 {
        let v = vec![0f32; n];
        assert!(active());
        assert_eq!(
            v.as_ptr() as usize % HUGE_PAGE,
            0,
            "large block not 2 MiB-aligned"
        );
        assert!(v.iter().all(|&x| x == 0.0), "zeroed block not zero");
        // dirty it, so that a reused block would show stale data if it were not zeroed again
        let mut w = v;
        w.iter_mut()
            .enumerate()
            .for_each(|(i, x)| *x = i as f32 + 1.0);
        drop(w);
    }
    // small requests keep the system allocator's layout (16-byte alignment, not 2 MiB)
    let small = vec![1u8; 1000];
    assert_ne!(small.as_ptr() as usize % HUGE_PAGE, 0);
    // just below the threshold: the system allocator's usual 16-byte alignment, not 2 MiB
    let below: Vec<u8> = Vec::with_capacity(HUGE_MIN - 1);
    assert_ne!(below.as_ptr() as usize % HUGE_PAGE, 0);
}

#[test]
fn growth_and_shrinking_keep_contents() {
    let mut v: Vec<u32> = Vec::new();
    // grows through small → large → larger blocks (realloc across the threshold)
    for i in 0..(3 * HUGE_MIN / 4) as u32 {
        v.push(i.wrapping_mul(2654435761));
    }
    assert!(v
        .iter()
        .enumerate()
        .all(|(i, &x)| x == (i as u32).wrapping_mul(2654435761)));
    // large → small
    v.truncate(1000);
    v.shrink_to_fit();
    assert!(v
        .iter()
        .enumerate()
        .all(|(i, &x)| x == (i as u32).wrapping_mul(2654435761)));
    // large → still large, smaller
    let mut w: Vec<u8> = (0..3 * HUGE_MIN).map(|i| (i % 251) as u8).collect();
    w.truncate(2 * HUGE_MIN);
    w.shrink_to_fit();
    assert!(w.iter().enumerate().all(|(i, &x)| x == (i % 251) as u8));
}

/// The `THPeligible` flag of the mapping in `/proc/self/smaps` that holds `addr`.
fn thp_eligible(addr: usize) -> Option<bool> {
    let smaps = std::fs::read_to_string("/proc/self/smaps").ok()?;
    let mut inside = false;
    for line in smaps.lines() {
        if let Some((range, _)) = line.split_once(' ') {
            if let Some((a, b)) = range.split_once('-') {
                if let (Ok(a), Ok(b)) = (usize::from_str_radix(a, 16), usize::from_str_radix(b, 16))
                {
                    inside = a <= addr && addr < b;
                    continue;
                }
            }
        }
        if inside {
            if let Some(v) = line.strip_prefix("THPeligible:") {
                return Some(v.trim() == "1");
            }
        }
    }
    None
}

#[test]
fn large_blocks_are_advised_where_thp_is_on() {
    let Ok(mode) = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled") else {
        return; // not Linux, or THP compiled out
    };
    if mode.contains("[never]") || std::env::var_os("CONTACTGEN_NO_HUGEPAGES").is_some() {
        return;
    }
    // a process with THP turned off for it (prctl PR_SET_THP_DISABLE, e.g. by a container
    // runtime) shows `THP_enabled: 0` and gets no huge pages whatever it advises
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    if status
        .lines()
        .any(|l| l.starts_with("THP_enabled:") && l.trim_end().ends_with('0'))
    {
        return;
    }
    let mut v = vec![0f32; 3 * HUGE_MIN / 4];
    v[0] = 1.0;
    let eligible = thp_eligible(v.as_ptr() as usize);
    // kernels before 5.x have no THPeligible line; with one, the block's mapping must carry it
    if let Some(e) = eligible {
        assert!(
            e,
            "a {} MiB block is not THP-eligible (THP mode {mode:?})",
            (v.len() * 4) >> 20
        );
    }
    // the block's second huge page too (the advice covers every whole 2 MiB page of it)
    assert_eq!(thp_eligible(v.as_ptr() as usize + HUGE_PAGE), eligible);
}

//! Flow sampling: the TRELLIS/Amodal3R Euler sampler with `rescale_t`, CFG on an interval and
//! recurrent guidance.

//! Image front end: image and mask loading, TRELLIS / Amodal3R preprocessing, the visible-part
//! crop, patch ratios.

//! A static 3-d tree over points for nearest-neighbour queries, and a multithreaded batch query.

use glam::Vec3;

const LEAF: usize = 8;

/// Balanced kd-tree: points are permuted in place so every node covers a contiguous range
/// `[lo, hi)`; the split of a node is at its median along the axis of largest extent.
pub struct KdTree {
    pts: Vec<Vec3>,
    nodes: Vec<Node>,
}

#[derive(Clone, Copy)]
struct Node {
    lo: u32,
    hi: u32,
    /// split axis (0..3) or 3 for a leaf
    axis: u8,
    split: f32,
    left: u32,
    right: u32,
}

impl KdTree {
    pub fn new(points: &[Vec3]) -> KdTree {
        let mut t = KdTree {
            pts: points.to_vec(),
            nodes: Vec::with_capacity(2 * points.len() / LEAF + 1),
        };
        if !points.is_empty() {
            t.build(0, points.len());
        }
        t
    }

    pub fn len(&self) -> usize {
        self.pts.len()
    }
    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    fn build(&mut self, lo: usize, hi: usize) -> u32 {
        let id = self.nodes.len() as u32;
        self.nodes.push(Node {
            lo: lo as u32,
            hi: hi as u32,
            axis: 3,
            split: 0.0,
            left: 0,
            right: 0,
        });
        if hi - lo <= LEAF {
            return id;
        }
        let (mn, mx) = self.pts[lo..hi]
            .iter()
            .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(a, b), p| {
                (a.min(*p), b.max(*p))
            });
        let ext = mx - mn;
        let axis = if ext.x >= ext.y && ext.x >= ext.z {
            0
        } else if ext.y >= ext.z {
            1
        } else {
            2
        };
        let mid = (lo + hi) / 2;
        self.pts[lo..hi].select_nth_unstable_by(mid - lo, |a, b| a[axis].total_cmp(&b[axis]));
        let split = self.pts[mid][axis];
        let left = self.build(lo, mid);
        let right = self.build(mid, hi);
        let n = &mut self.nodes[id as usize];
        n.axis = axis as u8;
        n.split = split;
        n.left = left;
        n.right = right;
        id
    }

    /// Squared distance from `q` to its nearest point (∞ for an empty tree).
    pub fn nearest_sq(&self, q: Vec3) -> f32 {
        let mut best = f32::INFINITY;
        if !self.nodes.is_empty() {
            self.search(0, q, &mut best);
        }
        best
    }

    fn search(&self, id: u32, q: Vec3, best: &mut f32) {
        let n = self.nodes[id as usize];
        if n.axis == 3 {
            for p in &self.pts[n.lo as usize..n.hi as usize] {
                let d = p.distance_squared(q);
                if d < *best {
                    *best = d;
                }
            }
            return;
        }
        let diff = q[n.axis as usize] - n.split;
        let (near, far) = if diff < 0.0 {
            (n.left, n.right)
        } else {
            (n.right, n.left)
        };
        self.search(near, q, best);
        if diff * diff < *best {
            self.search(far, q, best);
        }
    }
}

/// Runs `f` over `items` on all available threads (std::thread::scope), keeping the order.
pub fn par_map<T: Sync, R: Send + Default + Clone>(
    items: &[T],
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(items.len().max(1));
    let mut out = vec![R::default(); items.len()];
    if threads <= 1 || items.len() < 1024 {
        for (o, it) in out.iter_mut().zip(items) {
            *o = f(it);
        }
        return out;
    }
    let chunk = items.len().div_ceil(threads);
    std::thread::scope(|s| {
        for (oc, ic) in out.chunks_mut(chunk).zip(items.chunks(chunk)) {
            let f = &f;
            s.spawn(move || {
                for (o, it) in oc.iter_mut().zip(ic) {
                    *o = f(it);
                }
            });
        }
    });
    out
}

/// Distance (unsquared) from every query point to its nearest point of `tree`, multithreaded.
pub fn nearest_distances(tree: &KdTree, queries: &[Vec3]) -> Vec<f32> {
    par_map(queries, |q| tree.nearest_sq(*q).sqrt())
}

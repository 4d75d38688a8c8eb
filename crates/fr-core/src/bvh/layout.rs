//! The tree's memory layout: 8-wide nodes of `f32` child boxes, the leaves' `f32` corner
//! packets for the ray prefilter, child references, and the outward `f32` rounding the boxes
//! are stored with (see the module docs' "Layout and precision").

use glam::DVec3;

/// Children per node.
pub(super) const WIDTH: usize = 8;
/// `count` of an unused child slot.
pub(super) const EMPTY: u32 = u32::MAX;

/// An 8-wide node: the boxes of up to eight children side by side, per axis (`lo[axis][k]`,
/// `hi[axis][k]`, `f32` rounded outward), so that one pass over eight lanes tests them all.
/// Child `k` is an inner node (`count[k] == 0`: node `index[k]`), a leaf (triangles from slot
/// `index[k]` in leaf order; `count[k] = packet << 4 | triangles`) or unused (`count[k] == EMPTY`, box inverted: it never hits).
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(64))]
pub(super) struct Node {
    pub(super) lo: [[f32; WIDTH]; 3],
    pub(super) hi: [[f32; WIDTH]; 3],
    pub(super) index: [u32; WIDTH],
    pub(super) count: [u32; WIDTH],
}

const _: () = assert!(std::mem::size_of::<Node>() == 256);

impl Node {
    pub(super) const UNUSED: Node = Node { lo: [[f32::INFINITY; WIDTH]; 3], hi: [[f32::NEG_INFINITY; WIDTH]; 3], index: [0; WIDTH], count: [EMPTY; WIDTH] };

    #[inline(always)]
    pub(super) fn child(&self, k: usize) -> Child {
        Child { index: self.index[k], count: self.count[k] }
    }
}

/// The corners of one leaf's triangles in `f32` (rounded to nearest), side by side
/// (`v[corner][axis][lane]`), for the ray casts' prefilter ([`RayPre::candidates`]). Unused
/// lanes are zero.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(64))]
pub(super) struct Packet {
    pub(super) v: [[[f32; WIDTH]; 3]; 3],
}

impl Packet {
    pub(super) fn new(tris: &[[DVec3; 3]]) -> Packet {
        let mut p = Packet { v: [[[0.0; WIDTH]; 3]; 3] };
        for (l, tri) in tris.iter().enumerate() {
            for (c, v) in tri.iter().enumerate() {
                for a in 0..3 {
                    p.v[c][a][l] = v[a] as f32;
                }
            }
        }
        p
    }
}

const _: () = assert!(super::MAX_LEAF <= WIDTH && super::MAX_LEAF < 16 && std::mem::size_of::<Packet>() == 320);

/// A child reference, as in [`Node`]: inner node `index` (`count == 0`) or a leaf (triangles
/// from slot `index`, `count = packet << 4 | triangles`).
#[derive(Debug, Clone, Copy)]
pub(super) struct Child {
    pub(super) index: u32,
    pub(super) count: u32,
}

impl Child {
    pub(super) const ROOT: Child = Child { index: 0, count: 0 };

    /// A leaf's encoded `count` (`triangles` in 1..=8, fits since `MAX_LEAF < 16`).
    pub(super) fn leaf_count(packet: usize, triangles: usize) -> u32 {
        assert!(packet < 1 << 28, "Bvh::new: too many leaves");
        ((packet as u32) << 4) | triangles as u32
    }

    #[inline(always)]
    pub(super) fn is_leaf(self) -> bool {
        self.count != 0
    }

    /// A leaf's triangle slots.
    #[inline(always)]
    pub(super) fn slots(self) -> std::ops::Range<usize> {
        self.index as usize..self.index as usize + (self.count & 15) as usize
    }

    /// A leaf's packet.
    #[inline(always)]
    pub(super) fn packet(self) -> usize {
        (self.count >> 4) as usize
    }
}

/// Largest `f32` not above `x` (then one more ulp down).
#[inline]
pub(super) fn f32_down(x: f64) -> f32 {
    let f = x as f32;
    let f = if f as f64 > x { f.next_down() } else { f };
    f.next_down()
}

/// Smallest `f32` not below `x` (then one more ulp up).
#[inline]
pub(super) fn f32_up(x: f64) -> f32 {
    let f = x as f32;
    let f = if (f as f64) < x { f.next_up() } else { f };
    f.next_up()
}

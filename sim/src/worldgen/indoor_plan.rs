//! The office floor's raster plan: every 0.5 m cell belongs to one space (corridor, room, hall),
//! doors are open edges between cells, and walls are extracted as maximal runs of edges that
//! separate two different spaces — so each wall exists once and knows which material each side
//! shows.

use rand_chacha::ChaCha8Rng;

use super::Builder;
use crate::rng::index;

/// Raster cell size in metres (the generators' layout grid).
pub(super) const RES: f64 = 0.5;
pub(super) const OUT: u16 = u16::MAX;
/// Side indices: south (min y), north (max y), west (min x), east (max x).
pub(super) const S: usize = 0;
pub(super) const N: usize = 1;
pub(super) const W: usize = 2;
pub(super) const E: usize = 3;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(super) enum Kind {
    Corridor,
    Room,
    Hall,
}

pub(super) struct Space {
    pub(super) kind: Kind,
    /// Cell rectangle [i0, j0, i1, j1), in raster cells.
    pub(super) cells: [usize; 4],
    pub(super) block: usize,
    pub(super) inner: u32,
    pub(super) door_side: usize,
    pub(super) connected: bool,
}

pub(super) struct Plan {
    pub(super) nx: usize,
    pub(super) ny: usize,
    pub(super) labels: Vec<u16>,
    /// Open horizontal edges: index j * nx + i is the edge under cell (i, j).
    pub(super) open_h: Vec<bool>,
    /// Open vertical edges: index j * (nx + 1) + i is the edge left of cell (i, j).
    pub(super) open_v: Vec<bool>,
    pub(super) spaces: Vec<Space>,
    /// Material of each block side as seen from the corridor.
    pub(super) block_sides: Vec<[u32; 4]>,
    pub(super) corridor_end: u32,
    pub(super) exterior: u32,
}

impl Plan {
    fn label(&self, i: isize, j: isize) -> u16 {
        if i < 0 || j < 0 || i as usize >= self.nx || j as usize >= self.ny {
            OUT
        } else {
            self.labels[j as usize * self.nx + i as usize]
        }
    }

    fn kind(&self, l: u16) -> Option<Kind> {
        (l != OUT).then(|| self.spaces[l as usize].kind)
    }

    pub(super) fn fill(&mut self, id: u16) {
        let [i0, j0, i1, j1] = self.spaces[id as usize].cells;
        for j in j0..j1 {
            for i in i0..i1 {
                self.labels[j * self.nx + i] = id;
            }
        }
    }

    /// Material seen by `viewer` on a wall whose other side is `other`, the wall being side
    /// `other_side` of the other space.
    fn seen(&self, viewer: u16, other: u16, other_side: usize) -> u32 {
        match self.kind(viewer) {
            None => self.exterior,
            Some(Kind::Corridor) => match self.kind(other) {
                None | Some(Kind::Corridor) => self.corridor_end,
                Some(_) => self.block_sides[self.spaces[other as usize].block][other_side],
            },
            Some(_) => self.spaces[viewer as usize].inner,
        }
    }

    /// Cells along side `side` of space `id`, each paired with the label across the wall.
    /// Returns (position along the side in cells from the rect start, neighbour label).
    fn side_neighbours(&self, id: u16, side: usize) -> Vec<u16> {
        let [i0, j0, i1, j1] = self.spaces[id as usize].cells;
        let (i0, j0, i1, j1) = (i0 as isize, j0 as isize, i1 as isize, j1 as isize);
        match side {
            S => (i0..i1).map(|i| self.label(i, j0 - 1)).collect(),
            N => (i0..i1).map(|i| self.label(i, j1)).collect(),
            W => (j0..j1).map(|j| self.label(i0 - 1, j)).collect(),
            _ => (j0..j1).map(|j| self.label(i1, j)).collect(),
        }
    }

    /// Opens `len` cells of side `side` of space `id`, starting `start` cells along it.
    fn open(&mut self, id: u16, side: usize, start: usize, len: usize) {
        let [i0, j0, i1, j1] = self.spaces[id as usize].cells;
        for k in start..start + len {
            match side {
                S => self.open_h[j0 * self.nx + i0 + k] = true,
                N => self.open_h[j1 * self.nx + i0 + k] = true,
                W => self.open_v[(j0 + k) * (self.nx + 1) + i0] = true,
                _ => self.open_v[(j0 + k) * (self.nx + 1) + i1] = true,
            }
        }
    }

    /// Tries to place an opening of `len` cells on `side` where every neighbour cell satisfies
    /// `ok`, at least `margin` cells from the side's ends. Returns the start cell.
    fn try_open(
        &mut self,
        rng: &mut ChaCha8Rng,
        id: u16,
        side: usize,
        len: usize,
        margin: usize,
        ok: impl Fn(&Plan, u16) -> bool,
    ) -> Option<usize> {
        let nb = self.side_neighbours(id, side);
        if nb.len() < len + 2 * margin {
            return None;
        }
        let starts: Vec<usize> =
            (margin..=nb.len() - len - margin).filter(|&s| nb[s..s + len].iter().all(|&l| ok(self, l))).collect();
        if starts.is_empty() {
            return None;
        }
        let s = starts[index(rng, starts.len())];
        self.open(id, side, s, len);
        Some(s)
    }
}

/// World coordinate of a raster line.
pub(super) fn m(c: usize) -> f64 {
    c as f64 * RES
}

pub(super) fn cells(v: f64) -> usize {
    (v / RES).round() as usize
}

/// A door or opening: space id, side, start cell along the side, length in cells.
pub(super) struct Door {
    pub space: u16,
    pub side: usize,
    pub start: usize,
    pub len: usize,
}

pub(super) fn place_doors(rng: &mut ChaCha8Rng, plan: &mut Plan, door: usize, halls: &[u16]) -> Vec<Door> {
    let mut doors = Vec::new();
    let is_corridor = |p: &Plan, l: u16| p.kind(l) == Some(Kind::Corridor);
    for &id in halls {
        for side in [S, N, W, E] {
            for _ in 0..2 {
                if let Some(start) = plan.try_open(rng, id, side, 6, 2, is_corridor) {
                    doors.push(Door { space: id, side, start, len: 6 });
                    plan.spaces[id as usize].connected = true;
                }
            }
        }
    }
    let rooms: Vec<u16> =
        (0..plan.spaces.len() as u16).filter(|&i| plan.spaces[i as usize].kind == Kind::Room).collect();
    for &id in &rooms {
        let pref = plan.spaces[id as usize].door_side;
        for side in std::iter::once(pref).chain([S, N, W, E].into_iter().filter(|&s| s != pref)) {
            if let Some(start) = plan.try_open(rng, id, side, door, 1, is_corridor) {
                doors.push(Door { space: id, side, start, len: door });
                plan.spaces[id as usize].connected = true;
                break;
            }
        }
    }
    // Rooms without a corridor (or unconnected halls) open into a connected neighbour;
    // repeat until nothing changes so chains of rooms are reached too.
    loop {
        let mut progress = false;
        for id in 0..plan.spaces.len() as u16 {
            if plan.spaces[id as usize].connected {
                continue;
            }
            let connected = |p: &Plan, l: u16| l != OUT && l != id && p.spaces[l as usize].connected;
            for side in [S, N, W, E] {
                let nb = plan.side_neighbours(id, side);
                let Some(&target) = nb.iter().find(|&&l| connected(plan, l)) else { continue };
                let same = move |p: &Plan, l: u16| l == target && connected(p, l);
                if let Some(start) = plan.try_open(rng, id, side, door, 0, same) {
                    doors.push(Door { space: id, side, start, len: door });
                    plan.spaces[id as usize].connected = true;
                    progress = true;
                    break;
                }
            }
        }
        if !progress {
            break;
        }
    }
    doors
}

/// Emits one wall per maximal run of raster edges separating two different spaces.
pub(super) fn extract_walls(plan: &Plan, b: &mut Builder, h: f64) {
    let wall_between = |l1: u16, l2: u16| {
        l1 != l2 && !(plan.kind(l1) == Some(Kind::Corridor) && plan.kind(l2) == Some(Kind::Corridor))
    };
    for j in 0..=plan.ny {
        let mut run: Option<(usize, (u32, u32))> = None;
        for i in 0..=plan.nx {
            let key = (i < plan.nx).then(|| {
                let (below, above) = (plan.label(i as isize, j as isize - 1), plan.label(i as isize, j as isize));
                (wall_between(below, above) && !plan.open_h[j * plan.nx + i])
                    .then(|| (plan.seen(above, below, N), plan.seen(below, above, S)))
            });
            let key = key.flatten();
            if run.map(|r| Some(r.1)) != Some(key) {
                if let Some((start, (l, r))) = run {
                    b.wall([m(start), m(j)], [m(i), m(j)], h, l, r);
                }
                run = key.map(|k| (i, k));
            }
        }
    }
    for i in 0..=plan.nx {
        let mut run: Option<(usize, (u32, u32))> = None;
        for j in 0..=plan.ny {
            let key = (j < plan.ny).then(|| {
                let (west, east) = (plan.label(i as isize - 1, j as isize), plan.label(i as isize, j as isize));
                (wall_between(west, east) && !plan.open_v[j * (plan.nx + 1) + i])
                    .then(|| (plan.seen(west, east, W), plan.seen(east, west, E)))
            });
            let key = key.flatten();
            if run.map(|r| Some(r.1)) != Some(key) {
                if let Some((start, (l, r))) = run {
                    b.wall([m(i), m(start)], [m(i), m(j)], h, l, r);
                }
                run = key.map(|k| (j, k));
            }
        }
    }
}

/// What the furnishing pass needs to know about the layout.
pub(super) struct PlanView {
    /// Rectangle of every space by id, in metres (x0, y0, x1, y1).
    pub rects: Vec<[f64; 4]>,
    /// Whether each space is an office room.
    pub is_room: Vec<bool>,
    /// Whether each space is an open hall.
    pub is_hall: Vec<bool>,
}

pub(super) fn plan_view(plan: &Plan) -> PlanView {
    let rect = |s: &Space| [m(s.cells[0]), m(s.cells[1]), m(s.cells[2]), m(s.cells[3])];
    PlanView {
        rects: plan.spaces.iter().map(rect).collect(),
        is_room: plan.spaces.iter().map(|s| s.kind == Kind::Room).collect(),
        is_hall: plan.spaces.iter().map(|s| s.kind == Kind::Hall).collect(),
    }
}

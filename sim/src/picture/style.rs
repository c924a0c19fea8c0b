//! The picture palette: chosen to stay legible over the lightened floor colours.

pub(crate) const BG: [u8; 3] = [28, 30, 34];
pub(crate) const TEXT: [u8; 3] = [236, 236, 236];
pub(crate) const SUBTLE: [u8; 3] = [160, 164, 172];
pub(crate) const SOLID: [u8; 3] = [118, 120, 128];
pub(crate) const GRID: [u8; 3] = [60, 60, 70];
pub(crate) const WALL: [u8; 3] = [34, 34, 40];
pub(crate) const ADDED: [u8; 3] = [255, 110, 20];
pub(crate) const ROUTE: [u8; 3] = [30, 110, 235];
pub(crate) const DRIVEN: [u8; 3] = [225, 20, 140];
pub(crate) const COLLISION: [u8; 3] = [220, 0, 0];
pub(crate) const START: [u8; 3] = [20, 160, 60];
pub(crate) const GOAL: [u8; 3] = [200, 30, 40];
pub(crate) const LABEL_BG: [u8; 3] = [40, 40, 48];

//! The pedestrian network: sidewalk rings around blocks joined by crosswalks.

use crate::geom::Vec2;

use super::CrosswalkId;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WalkEdgeKind {
    Sidewalk,
    Crosswalk(CrosswalkId),
}

#[derive(Clone, Copy, Debug)]
pub struct WalkEdge {
    pub a: usize,
    pub b: usize,
    pub kind: WalkEdgeKind,
    pub len: f64,
    /// For sidewalk edges: unit normal pointing from the block towards the road.
    pub outward: Vec2,
}

/// Nodes are sidewalk-ring corners; edges are ring sides and crosswalks.
#[derive(Clone, Debug, Default)]
pub struct WalkGraph {
    pub nodes: Vec<Vec2>,
    pub edges: Vec<WalkEdge>,
    /// Edges touching each node.
    pub adjacent: Vec<Vec<usize>>,
}

impl WalkGraph {
    pub fn add_node(&mut self, p: Vec2) -> usize {
        self.nodes.push(p);
        self.adjacent.push(Vec::new());
        self.nodes.len() - 1
    }

    pub fn add_edge(&mut self, a: usize, b: usize, kind: WalkEdgeKind) -> usize {
        let d = self.nodes[b] - self.nodes[a];
        let len = d.norm();
        // Ring sides are added counter-clockwise, so the road lies to their right.
        let outward = match kind {
            WalkEdgeKind::Sidewalk => Vec2::new(d.y, -d.x) / len,
            WalkEdgeKind::Crosswalk(_) => Vec2::zeros(),
        };
        self.edges.push(WalkEdge { a, b, kind, len, outward });
        let id = self.edges.len() - 1;
        self.adjacent[a].push(id);
        self.adjacent[b].push(id);
        id
    }

    /// The other end of `edge` seen from `node`.
    pub fn other(&self, edge: usize, node: usize) -> usize {
        let e = &self.edges[edge];
        if e.a == node { e.b } else { e.a }
    }

    /// The point at distance `s` from end `a` of an edge.
    pub fn point(&self, edge: usize, s: f64) -> Vec2 {
        let e = &self.edges[edge];
        let (pa, pb) = (self.nodes[e.a], self.nodes[e.b]);
        pa + (pb - pa) * (s / e.len).clamp(0.0, 1.0)
    }
}

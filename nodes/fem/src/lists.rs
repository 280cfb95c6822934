//! Lists that change where a cut reached without a pass over the others: a compressed sparse
//! layout (the rows of a CSR, the columns of a CSC) in which each list owns a range of one shared
//! array, possibly longer than the list. A list rewritten stays where it is while it fits its
//! range, else moves to the array's end with room to grow by half again; a renumbering moves
//! only the ranges of the lists it names. The ranges a list left are holes, packed away once
//! they are a quarter of the array: each hole slot was left by a list that moved, so the
//! packing costs, over many changes, a constant per slot that moved — proportional to what the
//! changes touched, not to the body (issue 24). The lists of a body just built are packed, so the
//! kernels streaming them read what they read before.

use crate::grid::NONE;

/// Lists of `T` over one array ([`Lists::get`]); parallel arrays (a system's values, 9 a slot)
/// follow its slots: a list that [`Lists::set`] reports moved, or a [`Lists::compact_with`],
/// gives them new places.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Lists<T> {
    /// List i is `data[start[i]..end[i]]` and owns `data[start[i]..room[i]]`.
    start: Vec<usize>,
    end: Vec<usize>,
    room: Vec<usize>,
    data: Vec<T>,
    /// Slots of `data` no list owns.
    holes: usize,
}

impl<T: Copy + Default> Lists<T> {
    /// The lists one after the other, with no room to spare.
    pub fn packed<'a, I>(lists: I) -> Self
    where
        I: IntoIterator<Item = &'a [T]>,
        T: 'a,
    {
        let mut s = Self::default();
        for l in lists {
            s.start.push(s.data.len());
            s.data.extend_from_slice(l);
            s.end.push(s.data.len());
            s.room.push(s.data.len());
        }
        s
    }

    /// How many lists.
    pub fn count(&self) -> usize {
        self.start.len()
    }

    /// The shared array's length: where a parallel array needs values.
    pub fn slots(&self) -> usize {
        self.data.len()
    }

    /// Slots no list owns.
    pub fn holes(&self) -> usize {
        self.holes
    }

    /// Entries in all the lists.
    pub fn entries(&self) -> usize {
        self.start.iter().zip(&self.end).map(|(s, e)| e - s).sum()
    }

    #[inline(always)]
    pub fn get(&self, i: usize) -> &[T] {
        &self.data[self.start[i]..self.end[i]]
    }

    #[inline(always)]
    pub fn get_mut(&mut self, i: usize) -> &mut [T] {
        &mut self.data[self.start[i]..self.end[i]]
    }

    /// List i's first slot.
    #[inline(always)]
    pub fn start(&self, i: usize) -> usize {
        self.start[i]
    }

    /// One past list i's last slot.
    #[inline(always)]
    pub fn end(&self, i: usize) -> usize {
        self.end[i]
    }

    pub fn starts(&self) -> &[usize] {
        &self.start
    }

    pub fn ends(&self) -> &[usize] {
        &self.end
    }

    /// The shared array (holes and spare room included: read it through the lists' ranges).
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// List i becomes `list`: in place where its range holds it, else at the array's end with
    /// room for half as many again (its old range a hole). True: it moved (a parallel array's
    /// values for it are not at its new slots).
    pub fn set(&mut self, i: usize, list: &[T]) -> bool {
        let s = self.start[i];
        if s + list.len() <= self.room[i] {
            self.data[s..s + list.len()].copy_from_slice(list);
            self.end[i] = s + list.len();
            return false;
        }
        self.holes += self.room[i] - s;
        let at = self.data.len();
        let room = list.len() + list.len() / 2;
        self.data.resize(at + room, T::default());
        self.data[at..at + list.len()].copy_from_slice(list);
        (self.start[i], self.end[i], self.room[i]) = (at, at + list.len(), at + room);
        true
    }

    /// A new list at the end (number [`Lists::count`]), empty: [`Lists::set`] gives it entries.
    pub fn push_empty(&mut self) {
        let at = self.data.len();
        self.start.push(at);
        self.end.push(at);
        self.room.push(at);
    }

    /// The lists renumbered: each (before, after) of `moves` takes list `before` to number
    /// `after`, or drops it (`after` [`NONE`]; its range a hole); then there are `count`
    /// lists. A number a list left and none came to, and a number past the old count, holds
    /// an empty list until it is [`Lists::set`]. Panics where the moves do not renumber (a
    /// number out of range, a list past `count` that does not move, two lists to one number).
    pub fn relabel(&mut self, count: usize, moves: &[(u32, u32)]) {
        let old = self.count();
        let taken: Vec<(usize, [usize; 3])> = moves
            .iter()
            .map(|&(b, a)| {
                let b = b as usize;
                assert!(b < old, "list {b} moved: there are {old}");
                (a as usize, [self.start[b], self.end[b], self.room[b]])
            })
            .collect();
        for &(b, a) in moves {
            let b = b as usize;
            if a == NONE {
                self.holes += self.room[b] - self.start[b];
            }
            (self.start[b], self.end[b], self.room[b]) = (0, 0, 0);
        }
        let len = old.max(count);
        self.start.resize(len, 0);
        self.end.resize(len, 0);
        self.room.resize(len, 0);
        for (a, [s, e, r]) in taken {
            if a == NONE as usize {
                continue;
            }
            assert!(a < count, "list moved to {a}: there are {count}");
            assert!(
                self.room[a] == self.start[a],
                "list moved to {a}, where a list still is"
            );
            (self.start[a], self.end[a], self.room[a]) = (s, e, r);
        }
        for i in count..old {
            assert!(
                self.room[i] == self.start[i],
                "list {i} neither moved nor dropped: there are {count} now"
            );
        }
        self.start.truncate(count);
        self.end.truncate(count);
        self.room.truncate(count);
    }

    /// Whether the holes are a quarter of the array (then [`Lists::compact_with`]).
    pub fn wants_compaction(&self) -> bool {
        4 * self.holes > self.data.len()
    }

    /// The lists packed again in their order, no room to spare; `moved(old start, new start,
    /// len)` for each non-empty list, to move a parallel array's values the same way.
    pub fn compact_with(&mut self, mut moved: impl FnMut(usize, usize, usize)) {
        let mut data = Vec::with_capacity(self.entries());
        for i in 0..self.count() {
            let (s, e) = (self.start[i], self.end[i]);
            let at = data.len();
            if e > s {
                moved(s, at, e - s);
            }
            data.extend_from_slice(&self.data[s..e]);
            (self.start[i], self.end[i], self.room[i]) = (at, data.len(), data.len());
        }
        self.data = data;
        self.holes = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn as_vecs(l: &Lists<u32>) -> Vec<Vec<u32>> {
        (0..l.count()).map(|i| l.get(i).to_vec()).collect()
    }

    #[test]
    fn lists_follow_sets_renumberings_and_compaction() {
        let lists: Vec<Vec<u32>> = vec![vec![0, 1], vec![0, 1, 2], vec![1, 2, 3], vec![2, 3]];
        let mut l = Lists::packed(lists.iter().map(|v| v.as_slice()));
        assert_eq!(as_vecs(&l), lists);
        assert_eq!((l.slots(), l.holes()), (10, 0));
        // shrinking stays in place, growing moves to the end with room
        assert!(!l.set(1, &[0, 1]));
        assert!(l.set(0, &[0, 1, 7]));
        assert_eq!(
            (l.start(0), l.end(0), l.slots(), l.holes()),
            (10, 13, 14, 2)
        );
        // and now fits where it went
        assert!(!l.set(0, &[0, 1, 7, 8]));
        // list 1 dropped, list 3 taking its number (a swap-remove), then one new list
        l.relabel(3, &[(1, NONE), (3, 1)]);
        assert_eq!(l.get(1), &[2, 3]);
        assert_eq!(l.get(2), &[1, 2, 3]);
        assert_eq!(l.holes(), 5);
        l.relabel(4, &[]);
        assert!(l.get(3).is_empty());
        l.set(3, &[9]);
        let before = as_vecs(&l);
        assert!(l.wants_compaction());
        let mut seen = Vec::new();
        l.compact_with(|s, t, n| seen.push((s, t, n)));
        assert_eq!(as_vecs(&l), before);
        assert_eq!((l.slots(), l.holes()), (10, 0));
        assert_eq!(seen[0], (10, 0, 4));
    }

    #[test]
    #[should_panic(expected = "neither moved nor dropped")]
    fn a_renumbering_that_loses_a_list_is_refused() {
        let mut l = Lists::packed([&[1u32][..], &[2], &[3]]);
        l.relabel(2, &[]);
    }
}

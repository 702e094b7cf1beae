"""The pair queue: order kept, given-back pairs first, clips waited for, restarts."""

from __future__ import annotations

import threading
import time

import numpy as np

from prefrl_nb.data.segments import Segment
from prefrl_nb.session.pairs import PairQueue, ReadyQuery


def seg() -> Segment:
    return Segment(obs=np.zeros((2, 1), np.float32), actions=np.zeros(2, np.int64),
                   next_obs=np.zeros((2, 1), np.float32))


def pair(qid: int, clip: bytes | None = None, unavailable: str | None = None) -> ReadyQuery:
    return ReadyQuery(id=qid, left=seg(), right=seg(), left_clip=clip, right_clip=clip,
                      fps=20.0, disagreement=None, clips_unavailable=unavailable,
                      true_preference=None)


def test_pairs_come_in_order_and_a_given_back_pair_comes_first() -> None:
    q = PairQueue()
    for i in (1, 2, 3):
        q.put(pair(i))
    a = q.take()
    b = q.take()
    assert (a and a.id, b and b.id) == (1, 2)
    assert q.give_back(1) and not q.give_back(1)
    taken = [q.take(), q.take(), q.take()]
    assert [t.id for t in taken if t] == [1, 3]


def test_a_viewer_waits_for_the_next_pairs_clips_rather_than_skipping_it() -> None:
    q = PairQueue()
    q.put(pair(1))
    q.put(pair(2, clip=b"mp4"))
    assert q.take(viewable=True) is None  # pair 2 is rendered, but pair 1 comes first
    assert [p.id for p in q.unrendered(2)] == [1]
    got: list[ReadyQuery | None] = []
    waiter = threading.Thread(target=lambda: got.append(q.take(5.0, viewable=True)))
    waiter.start()
    time.sleep(0.1)
    q.set_clips(1, b"left", b"right", None)
    waiter.join()
    assert got and got[0] is not None and got[0].id == 1 and got[0].left_clip == b"left"
    assert q.unrendered(None) == []


def test_answers_and_undo() -> None:
    q = PairQueue()
    q.put(pair(7, unavailable="no clips here"))
    shown = q.take(viewable=True)  # no clips possible: viewable as it is
    assert shown is not None
    assert q.answered(7, comparison_id=70) is shown
    assert q.undone(70) is shown  # held again
    assert q.answered(7, comparison_id=71) is shown
    assert q.undone(99) is None


def test_a_restart_renders_again_what_nobody_holds() -> None:
    q = PairQueue()
    for i in (1, 2, 3):
        q.put(pair(i))
    held = q.take()
    assert held is not None and held.id == 1
    q.restart([1, 2, 3, 4])
    assert q.depth() == 0
    again = [q.next_to_render_again() for _ in range(4)]
    assert again == [2, 3, 4, None]  # pair 1 is still on someone's screen

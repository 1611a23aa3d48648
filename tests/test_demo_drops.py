"""``demo --drop``'s operator script (``DropScript``) on a fake session: what it decides from the
follower's state, asked afresh, never from the demo's own ``measured`` subscription, which lags
seconds behind on a loaded machine (a clean-clone CI run under load saw one outage take 14 s to
be over in the script's eyes, and the last drop never made)."""

from __future__ import annotations

import json
from types import SimpleNamespace

from common.keys import Keys
from sher_teleop.demo import DropScript, Watch


class Session:
    """Answers ``status/follower`` with ``state``; records what is put."""

    def __init__(self, keys: Keys) -> None:
        self.keys, self.state, self.puts, self.answer_on = keys, "following", [], keys.status_follower

    def get(self, key, timeout):
        assert key == self.keys.status_follower and timeout <= 1.0
        doc = json.dumps(
            {
                "role": "follower",
                "state": self.state,
                "fault": "hyperion: connection lost" if self.state == "fault" else None,
            }
        )
        ok = SimpleNamespace(key_expr=self.answer_on, payload=SimpleNamespace(to_string=lambda: doc))
        return [SimpleNamespace(ok=ok)]

    def put(self, key, payload):
        self.puts.append(key)


class Lines:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def write(self, text):
        self.lines.append(text.strip())

    def flush(self):
        pass


def lagging_watch(state: str) -> Watch:
    watch = Watch()
    watch.last = SimpleNamespace(state=state, fault="an old fault" if state == "fault" else None)
    return watch


def test_an_outage_is_over_once_the_follower_says_so_even_if_the_measured_stream_still_shows_the_fault():
    keys = Keys()
    session, lab = Session(keys), Lines()
    script = DropScript([("hyperion", 1.0, 0.5), ("netft", 2.0, 0.5)], lab, session, keys)
    watch = lagging_watch("following")
    script.step(1.0, watch)
    assert lab.lines == ["drop hyperion"]
    session.state = "fault"
    watch = lagging_watch("fault")  # from here on the subscription stays seconds behind
    script.step(1.55, watch)
    assert lab.lines[-1] == "restore hyperion"
    script.step(2.55, watch)  # the link is back for a second: the operator resets
    assert len(session.puts) == 1
    session.state = "idle"
    script.step(2.65, watch)
    assert script.drops[0]["phase"] == "cleared" and script.drops[0]["fault"] == "hyperion: connection lost"
    session.state = "following"
    script.step(2.75, watch)  # following again; the next drop's time has come
    assert script.drops[0]["resumed"] and lab.lines[-1] == "drop netft"
    assert len(session.puts) == 1, session.puts  # no reset of a follower that had left its fault


def test_an_answer_on_another_key_is_not_the_followers_and_the_stream_is_the_fallback():
    keys = Keys()
    session, lab = Session(keys), Lines()
    session.answer_on = keys.root + "/status/leader/omni-2"  # a leader answering for the follower
    session.state = "following"
    script = DropScript([("galil", 0.0, 0.5)], lab, session, keys)
    script.step(0.1, lagging_watch("fault"))
    assert lab.lines == []  # the stream's fault, not the impostor's "following"
    script.step(0.2, lagging_watch("following"))
    assert lab.lines == ["drop galil"]


def test_a_drop_begins_in_a_held_session_but_not_before_the_operator_engaged():
    """On a loaded machine a session flickers into hold (a late leader sample): the drop is made then
    too, not put off until the end of the run; never while the follower is idle or in fault."""
    keys = Keys()
    session, lab = Session(keys), Lines()
    script = DropScript([("netft", 1.0, 0.5)], lab, session, keys)
    for t, state in ((1.0, "idle"), (1.1, "fault")):
        session.state = state
        script.step(t, lagging_watch(state))
    assert lab.lines == []
    session.state = "hold"
    script.step(1.2, lagging_watch("hold"))
    assert lab.lines == ["drop netft"]


def test_the_fault_of_an_outage_is_the_status_s_never_the_lagging_stream_s():
    """Found by review: with the status silent, the second drop recorded the first one's fault from the
    stream; and a document on the follower's key with another role is not the follower's word."""
    keys = Keys()
    session, lab = Session(keys), Lines()
    script = DropScript([("netft", 0.0, 0.5)], lab, session, keys)
    script.step(0.1, lagging_watch("following"))
    assert lab.lines == ["drop netft"]
    session.get = lambda key, timeout: []  # the follower does not answer in time
    script.step(0.2, lagging_watch("fault"))
    assert script.drops[0]["fault"] is None  # "an old fault" of the stream is not taken
    doc = json.dumps({"role": "leader", "state": "fault", "fault": "netft: a leader's word"})
    ok = SimpleNamespace(key_expr=keys.status_follower, payload=SimpleNamespace(to_string=lambda: doc))
    session.get = lambda key, timeout: [SimpleNamespace(ok=ok)]
    script.step(0.3, lagging_watch("following"))
    assert script.drops[0]["fault"] is None

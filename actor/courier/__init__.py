"""The courier: everything an actor does on the network, on the far side of the ring from its loop.

Every tick (10 ms) it takes the rows the loop wrote, numbers them, appends the batch to the
journal and publishes it; sends episode summaries and a heartbeat; takes acknowledgements
(the journal forgets what they cover); resends what stays unacknowledged for a while, or at
once when a learner appears; and puts each newer valid snapshot into the loop's slot. A
message that fails validation is counted, logged and dropped; nothing here can stop the loop.

Publishing uses congestion control DROP (a put never blocks for long); what Zenoh drops, or
loses while a peer reconnects, stays in the journal until acknowledged, and is sent again.

| module         | what it holds                                                                      |
|----------------|------------------------------------------------------------------------------------|
| ``core``       | ``Courier``: the parts composed and the tick; ``run_courier``: session, courier, run |
| ``outbox``     | rows out: batching, journal appends, publishing, acks, resends and the resend window |
| ``snapshots``  | snapshot intake: decode, signature, replay/version check (``snapshot_version.json``), the loop's slot |
| ``episodes``   | episode accounting from the rows: open episodes, success, aborted ones, the Episode messages |
| ``status``     | the heartbeat's values and the Rerun telemetry                                       |
| ``publisher``  | publishers whose put never blocks for long nor raises (failures counted)             |
| ``settings``   | ``CourierIdentity`` (whom it speaks for) and ``CourierSettings`` (how often it does what) |
| ``launch``     | ``CourierLaunch``: all a courier is started with, one typed value (JSON across processes) |
| ``__main__``   | ``python -m actor.courier``: the hardware actor's courier process                     |
"""

from actor.courier.core import Courier, run_courier
from actor.courier.launch import CourierLaunch, LaunchError
from actor.courier.settings import CourierIdentity, CourierSettings, preset

__all__ = ["Courier", "CourierIdentity", "CourierLaunch", "CourierSettings", "LaunchError", "preset", "run_courier"]

"""A weight sync for the multi-process collectors that reports a worker's failure instead of
waiting for it forever.

Why: in TorchRL 0.14.1 a collector worker applies new weights in a background thread
(``SharedMemWeightSyncScheme._background_receive_loop``). When applying them raises, the
thread logs "Background receiver error: ..." and sends no acknowledgement; the trainer waits
for that acknowledgement with no timeout (``_wait_for_ack``), so the run stops for good with
no error. That is how the two multisync runs of about twenty that stalled for good stopped
(the trainer in ``_wait_for_ack``, gdb ``py-bt``; the worker's log line).

:class:`ReportingWeightSyncScheme` keeps TorchRL's shared-memory transport and changes two
things: the worker acknowledges a failure too (with its traceback), and the trainer waits at
most ``ack_timeout_s``. Either way it raises :class:`WeightSyncError` naming the worker, which
``CollectorDataset`` answers with a fresh collector, and the log says why.
"""

from __future__ import annotations

import queue
import traceback

from torchrl._utils import logger as torchrl_logger
from torchrl.weight_update import SharedMemWeightSyncScheme


class WeightSyncError(RuntimeError):
    """A collector worker failed to apply new weights, or did not answer in time."""


class ReportingWeightSyncScheme(SharedMemWeightSyncScheme):
    """``SharedMemWeightSyncScheme`` whose workers acknowledge failures and whose sender waits
    at most ``ack_timeout_s`` seconds per worker (see the module docstring)."""

    def __init__(self, ack_timeout_s: float = 60.0, **kwargs):
        super().__init__(**kwargs)
        if not ack_timeout_s > 0:
            raise ValueError(f"ReportingWeightSyncScheme: ack_timeout_s={ack_timeout_s} must be > 0")
        self.ack_timeout_s = float(ack_timeout_s)

    # ------------------------------------------------------------------ worker side
    def _apply_received_weights(self) -> None:
        """What TorchRL's receiver does on "receive": the shared weights into the model, then
        into the worker's collector (which also bumps its policy version)."""
        if self._receiver_shared_weights is not None and self.model is not None:
            self._strategy.apply_weights(self.model, self._receiver_shared_weights, inplace=True)
        if self.context is not None and hasattr(self.context, "update_policy_weights_"):
            self.context.update_policy_weights_(model_id=self._model_id or "policy",
                                                policy_or_weights=self._receiver_shared_weights)

    def _background_receive_loop(self):
        while not self._stop_event.is_set():
            try:
                instruction = self._wait_for_instruction()
            except Exception as err:  # noqa: BLE001 - as TorchRL: keep listening
                torchrl_logger.warning(f"ReportingWeightSyncScheme: instruction queue: {err}")
                continue
            if instruction is None:
                continue
            if instruction == "stop":
                break
            if instruction != "receive":
                torchrl_logger.warning(f"ReportingWeightSyncScheme: unknown instruction {instruction!r}")
                continue
            try:
                self._apply_received_weights()
            except Exception:  # noqa: BLE001 - reported to the trainer, which decides
                tb = traceback.format_exc()
                torchrl_logger.error(f"ReportingWeightSyncScheme: applying new weights failed:\n{tb}")
                self._send_ack(f"error: {tb}")
            else:
                self._send_ack("updated")

    # ------------------------------------------------------------------ trainer side
    def _wait_for_ack(self, worker_ids=None, timeout: float | None = None) -> None:
        if not self._ack_queues:
            return
        if worker_ids is None:
            workers = list(self._ack_queues)
        elif isinstance(worker_ids, int):
            workers = [worker_ids]
        else:
            workers = list(worker_ids)
        wait = self.ack_timeout_s if timeout is None else timeout
        for w in workers:
            try:
                ack = self._ack_queues[w].get(timeout=wait)
            except queue.Empty:
                raise WeightSyncError(f"collector worker {w} did not acknowledge the new weights "
                                      f"within {wait:g} s") from None
            if ack != "updated":
                raise WeightSyncError(f"collector worker {w} failed to apply the new weights:\n"
                                      f"{str(ack).removeprefix('error: ')}")


__all__ = ["ReportingWeightSyncScheme", "WeightSyncError"]

// What the clinic does with the recording once it has it, as the patient sees it: the visit's
// processing jobs (GET /api/device/visit, polled every few seconds until the newest ends):
// received (queued), processing with its progress, ready, or failed with the reason in plain
// words (the clinician sees the same reason) and, where recording again helps, a button for it.

export const POLL_MS = 3000;
// Reasons a new recording does not mend: the clinic has the recording and looks at it.
const NOT_AGAIN = ['visit_closed', 'crashed', 'failed'];

/** The job of this recording: the newest of jobs once there are more than before (how many
 * the visit had when this recording was sent), else null (not processed yet). */
export function jobOf(jobs, before) {
  return Array.isArray(jobs) && jobs.length > before ? jobs[jobs.length - 1] : null;
}

/** How to show job (null: received, not yet queued): {key (strings), vars, reasonKey (the
 * strings key of a failure's reason), again (offer to record again), final (stop polling)}. */
export function jobStatus(job) {
  const base = { vars: {}, reasonKey: null, again: false, final: false };
  if (!job || job.state === 'queued') return { ...base, key: 'jobReceived' };
  if (job.state === 'processing') {
    return { ...base, key: 'jobProcessing', vars: { percent: Math.floor(100 * (job.progress || 0)) } };
  }
  if (job.state === 'ready') return { ...base, key: 'jobReady', final: true };
  const again = !NOT_AGAIN.includes(job.reason);
  return { ...base, key: again ? 'jobFailedAgain' : 'jobFailed', reasonKey: `reason_${job.reason}`, again, final: true };
}

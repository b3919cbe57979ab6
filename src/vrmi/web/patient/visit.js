// The visit from the server: redeeming the invitation (the link's fragment, which never
// reaches the server's logs, or the short code) for a device credential kept in this
// browser's storage, one per visit, and the visit itself with that credential after a reload.
//   POST /api/join {"invite": SECRET} | {"code": "ABCD-EFGH"} -> {"device", "visit"}
//   GET  /api/device/visit (Authorization: Bearer DEVICE)    -> {"visit"}
// The visit: {id, clinic, clinician, protocol: [step ids], language?, jobs: [{state, progress,
// reason, error}]}: the processing of what was sent, oldest first.

const PREFIX = 'vrmi.patient.';

/** The link's fragment: {invite, code, visit} (each a string or null). */
export function parseFragment(hash) {
  const params = new URLSearchParams(String(hash || '').replace(/^#/, ''));
  return { invite: params.get('invite'), code: params.get('code'), visit: params.get('visit') };
}

/** The strings/en.js key that says, in plain words, why the server refused (status 0: no answer). */
export function errorKey(status) {
  return { 0: 'errorOffline', 401: 'errorExpired', 403: 'errorRevoked', 404: 'errorUnknown', 409: 'errorUsed' }[status]
    ?? (status === 400 ? 'errorUnknown' : 'errorServer');
}

export class VisitError extends Error {
  constructor(status, message) {
    super(message || `the server answered ${status}`);
    this.status = status;
  }
}

async function call(fetchFn, path, init) {
  let r;
  try {
    r = await fetchFn(path, { ...init, cache: 'no-store', credentials: 'omit' });
  } catch (e) {
    throw new VisitError(0, String(e && e.message ? e.message : e));
  }
  const body = await r.json().catch(() => ({}));
  if (!r.ok) throw new VisitError(r.status, body.error);
  return body;
}

/** The SHA-256 (hex) of an invitation secret: what the storage keeps of it. */
export async function secretHash(secret) {
  const digest = await crypto.subtle.digest('SHA-256', new TextEncoder().encode(secret));
  return [...new Uint8Array(digest)].map((b) => b.toString(16).padStart(2, '0')).join('');
}

/** The visit for fragment {invite, code, visit}: from the stored credential when this browser
 * already redeemed that invitation (the server would refuse it a second time), else by
 * redeeming it. -> {device, visit}; VisitError when the server refuses or cannot be reached.
 * storage: a Storage (localStorage); fetchFn: fetch. */
export async function openVisit(fragment, storage, fetchFn) {
  const hash = fragment.invite ? await secretHash(fragment.invite) : null;
  const known = fragment.visit ?? (hash && storage.getItem(`${PREFIX}invite.${hash}`));
  const device = known ? storage.getItem(`${PREFIX}device.${known}`) : null;
  if (device) return { device, visit: await fetchVisit(device, fetchFn) };
  if (!fragment.invite && !fragment.code) throw new VisitError(404, 'no invitation in the link');
  const body = fragment.invite ? { invite: fragment.invite } : { code: fragment.code };
  const joined = await call(fetchFn, '/api/join', {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(body),
  });
  storage.setItem(`${PREFIX}device.${joined.visit.id}`, joined.device);
  if (hash) storage.setItem(`${PREFIX}invite.${hash}`, joined.visit.id);
  return { device: joined.device, visit: joined.visit };
}

/** The visit again with the device's credential (its jobs' progress, polled). */
export async function fetchVisit(device, fetchFn) {
  const { visit } = await call(fetchFn, '/api/device/visit', { headers: { Authorization: `Bearer ${device}` } });
  return visit;
}

/** Forget this visit's credential (the patient stopped and deleted). */
export function forgetVisit(storage, visitId) {
  storage.removeItem(`${PREFIX}device.${visitId}`);
  for (let i = storage.length - 1; i >= 0; i--) {
    const key = storage.key(i);
    if (key && key.startsWith(`${PREFIX}invite.`) && storage.getItem(key) === visitId) storage.removeItem(key);
  }
}

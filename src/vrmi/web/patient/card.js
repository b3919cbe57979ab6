// The card calibration: a photo of the hand flat beside a bank card (any card of the standard
// ID-1 size, 85.60 x 53.98 mm), and the hand's landmarks detected in that same photo, sent to
// the clinic's server, which finds the card's outline and measures the hand from it
// (POST /api/device/card, clinic/device_api.py; it keeps no copy of the photo).
import { VisitError } from './visit.js';

/** The photo (a JPEG Blob) and the hand's landmarks ([x, y, z] fractions of the photo) ->
 * the server's answer {found: true, hand_length_mm} or {found: false, reason: 'no_card' |
 * 'not_a_hand_length'}; VisitError when it refuses or cannot be reached. */
export async function measureCard(photo, landmarks, device, fetchFn) {
  const form = new FormData();
  form.append('hand', JSON.stringify(landmarks.map(([x, y]) => [x, y])));
  form.append('photo', photo, 'card.jpg');
  let r;
  try {
    r = await fetchFn('/api/device/card', { method: 'POST', body: form, cache: 'no-store', credentials: 'omit',
      headers: { Authorization: `Bearer ${device}` } });
  } catch (e) {
    throw new VisitError(0, String(e && e.message ? e.message : e));
  }
  const body = await r.json().catch(() => ({}));
  if (!r.ok) throw new VisitError(r.status, body.error);
  return body;
}

/** The strings key that tells the patient why no length came of the photo. */
export function cardProblemKey(answer) {
  if (answer.status !== undefined) return answer.status === 0 ? 'cardOffline' : 'cardRefused';
  return answer.reason === 'not_a_hand_length' ? 'cardNotHand' : 'cardNone';
}

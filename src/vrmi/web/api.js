// The clinic's JSON API as the page calls it: the session rides in its HttpOnly cookie, and
// every call carries the CSRF value the sign-in answered.

/** fetch() as JSON with the page's CSRF header -> [status, body]; a network error is status 0. */
export async function call(state, method, path, body) {
  const headers = { 'X-Vrmi-CSRF': state.clinic.csrf || '' };
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  try {
    const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    const json = r.headers.get('Content-Type')?.startsWith('application/json') ? await r.json() : {};
    return [r.status, json];
  } catch {
    return [0, { error: 'the clinic cannot be reached; check the connection' }];
  }
}

/** The visit's stored recording the page plays (recordings: the visit's list, sha: the
 * SHA-256 of the recording blob loaded), or undefined for a live stream or an old upload. */
export const playedRecording = (recordings, sha) => recordings.find((r) => r.kind === 'recording'
  && r.sha256 === sha);

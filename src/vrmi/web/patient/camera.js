// The camera: opened only after consent, the front or the back one, and why it could not
// open in words the patient can act on (strings/en.js camera* keys).

/** The video stream of the camera facing 'user' (front) or 'environment' (back). */
export async function openCamera(facing) {
  if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
    throw Object.assign(new Error('no mediaDevices'), { name: 'InsecureContextError' });
  }
  return navigator.mediaDevices.getUserMedia({
    audio: false,
    video: { facingMode: { ideal: facing }, width: { ideal: 1280 }, height: { ideal: 720 } },
  });
}

/** How many cameras the browser lists (0 when it will not say). */
export async function countCameras() {
  try {
    const devices = await navigator.mediaDevices.enumerateDevices();
    return devices.filter((d) => d.kind === 'videoinput').length;
  } catch {
    return 0;
  }
}

/** Stop every track of stream (null: nothing to stop). */
export function stopCamera(stream) {
  if (stream) for (const track of stream.getTracks()) track.stop();
}

/** The problem an error from getUserMedia is: 'Denied', 'None', 'Busy', 'Insecure' or 'Other'
 * (the strings are camera<Problem>Title and camera<Problem>). */
export function cameraProblem(error) {
  const name = error && error.name;
  if (name === 'NotAllowedError' || name === 'SecurityError' || name === 'PermissionDeniedError') return 'Denied';
  if (name === 'NotFoundError' || name === 'OverconstrainedError' || name === 'DevicesNotFoundError') return 'None';
  if (name === 'NotReadableError' || name === 'TrackStartError' || name === 'AbortError') return 'Busy';
  if (name === 'InsecureContextError') return 'Insecure';
  return 'Other';
}

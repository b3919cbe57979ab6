// The page's screens and words: one <section data-screen> shown at a time, every element with
// data-t="key" given its text from strings.js in the state's language.
import { translate } from './strings.js';

/** The text for key in the state's language, with the visit's names. */
export function text(state, key, vars = {}) {
  const visit = state.visit || {};
  return translate(state.language, key, { clinic: visit.clinic ?? '', clinician: visit.clinician ?? '', ...vars });
}

/** Fill every [data-t] under root. */
export function applyStrings(state, root = document) {
  document.documentElement.lang = state.language;
  for (const el of root.querySelectorAll('[data-t]')) el.textContent = text(state, el.dataset.t);
  document.title = text(state, 'title');
}

/** Show screen name (its section), hide the others; the first heading takes the focus so a
 * screen reader announces the change. */
export function show(state, name) {
  state.screen = name;
  for (const section of document.querySelectorAll('[data-screen]')) section.hidden = section.dataset.screen !== name;
  const heading = document.querySelector(`[data-screen="${name}"] h1, [data-screen="${name}"] h2`);
  if (heading) { heading.tabIndex = -1; heading.focus({ preventScroll: true }); }
}

/** Set one element's text from a key (or clear it with null). */
export function say(state, el, key, vars = {}) {
  el.textContent = key ? text(state, key, vars) : '';
}

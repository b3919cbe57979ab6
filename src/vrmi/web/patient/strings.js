// The page's words: one table per language (strings/*.js), English first and complete. The
// language is the first of the browser's (navigator.languages) that has a table; else the
// visit's; else English. A key a table lacks falls back to English.
import en from './strings/en.js';
import fr from './strings/fr.js';

export const TABLES = { en, fr };

/** The language code to use: the first of wanted (e.g. ['fr-CA', 'en']) with a table. */
export function pickLanguage(wanted) {
  for (const tag of wanted) {
    const code = String(tag || '').toLowerCase().split('-')[0];
    if (Object.hasOwn(TABLES, code)) return code;
  }
  return 'en';
}

/** The text for key in language, {name} replaced by vars[name]. */
export function translate(language, key, vars = {}) {
  const table = TABLES[language] || en;
  const text = Object.hasOwn(table, key) ? table[key] : en[key];
  if (text === undefined) throw new Error(`no text for ${key}`);
  return text.replace(/\{(\w+)\}/g, (m, name) => (Object.hasOwn(vars, name) ? String(vars[name]) : m));
}
